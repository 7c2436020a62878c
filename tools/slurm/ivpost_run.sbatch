#!/bin/bash
# `ivpost run` over MPI ranks on a Slurm cluster (docs/distributed.md, "A Slurm cluster").
#
#   sbatch tools/slurm/ivpost_run.sbatch experiments/kitchen2d_pour.yaml
#   sbatch tools/slurm/ivpost_run.sbatch experiments/fetchbox_push.yaml --out runs/push_64
#   sbatch tools/slurm/ivpost_run.sbatch --resume runs/push_64      # any rank count
#   sbatch --nodes=8 tools/slurm/ivpost_run.sbatch SPEC              # the #SBATCH lines are defaults
#
# Submit from the repository root (or set IVPOST to the binary): every node must
# see the binary, the spec, the files it names (a policy, a command simulator)
# and the run directory at the same paths, on a shared filesystem. Only rank 0
# writes the run directory.
#
# One task is one rank; --cpus-per-task should equal the spec's
# simulator.workers (each rank runs that many env workers; the paper's specs
# say 2: set simulator.workers=1 with --set for one core per rank).
#
# Launch: `srun --mpi=pmix` (Slurm starts the ranks through PMIx; `srun
# --mpi=list` shows what your Slurm offers, pmix_v3 or pmi2 work too), or
# IVPOST_LAUNCHER=mpirun for OpenMPI's mpirun inside the allocation (it reads
# the Slurm allocation itself). ivpost knows it was launched as one of K ranks
# from PMI_SIZE, OMPI_COMM_WORLD_SIZE or SLURM_STEP_NUM_TASKS (ivpost/dist/comm.h).
# No `module load` lines: add your site's (OpenMPI, the LibTorch ivpost was built with).
#
#SBATCH --job-name=ivpost-run
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=16
#SBATCH --cpus-per-task=2
#SBATCH --time=04:00:00
#SBATCH --output=ivpost-run-%j.out
set -euo pipefail

if [ "$#" -lt 1 ]; then
  echo "usage: sbatch tools/slurm/ivpost_run.sbatch SPEC [ivpost run options] | --resume RUN_DIR" >&2
  exit 2
fi
cd "${SLURM_SUBMIT_DIR:-.}"
IVPOST="${IVPOST:-$PWD/build/bin/ivpost}"
LAUNCHER="${IVPOST_LAUNCHER:-srun}"
# One torch intra-op thread per rank: the env workers are the parallelism.
export OMP_NUM_THREADS=1

echo "ivpost run $* on ${SLURM_NTASKS:-?} ranks (${SLURM_JOB_NUM_NODES:-?} nodes), $(date -u)"
case "$LAUNCHER" in
  srun)
    # --kill-on-bad-exit: a rank that fails ends the step at once (rank 0 says why).
    exec srun --mpi=pmix --kill-on-bad-exit=1 "$IVPOST" run "$@"
    ;;
  mpirun)
    exec mpirun "$IVPOST" run "$@"
    ;;
  *)
    echo "IVPOST_LAUNCHER must be srun or mpirun, not '$LAUNCHER'" >&2
    exit 2
    ;;
esac
