# A small task-selection experiment (docs/selection.md, "Over MPI ranks"): the
# protocol of task_selection.yaml on one subset, with the quickstart
# certificates (fetchbox_*_small.yaml: 4 rounds of 200 rollouts) and 200
# trials with the belief_rollouts reference on 8 draws (3,600 rollouts), one
# rollout worker per process (per rank under mpirun). Minutes on 2 cores;
# the same files under mpirun -np K for any K:
#   ivpost select-experiment experiments/selection_fetchbox_small.yaml
#   mpirun -np 2 ivpost select-experiment experiments/selection_fetchbox_small.yaml --set output.dir=/tmp/sel2
name: selection_fetchbox_small
seed: 1
trials: 200
belief: {centre_mean: 0.5, centre_std: 0.7, width: 0.1, samples: 200, rollouts: 8}
policies:
  - {name: push, spec: fetchbox_push_small.yaml, set: [inference.flow.support=box, simulator.workers=1]}
  - {name: pickplace, spec: fetchbox_pickplace_small.yaml, set: [inference.flow.support=box, simulator.workers=1]}
subsets:
  - {name: s0_w_h, parameters: [x, y, radius, half_height]}
output: {dir: results/selection_fetchbox_small}
