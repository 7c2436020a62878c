# DDPG + HER on our Fetch-like Push (docs/her.md). One process standing in for
# N = 8 MPI workers: 2N rollouts per cycle and batch 256N, n_cycles 50 and
# n_batches 40 kept (docs/her.md: TD issue #19 shows plain 1-worker
# settings fail; TD's 8-worker Push reaches ~90% after ~0.65M env steps).
# Resumes from output.training_dir (kept in the repository) when interrupted.
name: her_push
seed: 1
threads: 1
workers: 2
task: push
her:
  epochs: 50
  cycles: 50
  batches: 40
  rollouts_per_cycle: 16
  batch_size: 2048
  # The 8 workers as stand-ins (docs/her.md, "Over MPI ranks"): 2 rollouts,
  # batch 256 and 2500 buffered episodes each, TD's per-worker setting; the
  # same learner in one process or under `mpirun -np 2|4|8`. The shipped policy
  # was trained before stand-ins existed (one buffer, one batch of 2048).
  stand_ins: 8
  test_rollouts: 100
  stop_success: 0.95
  stop_epochs: 3
output:
  training_dir: policies/training/push
  policy: policies/fetch_push.pt
  final_eval_episodes: 1000
