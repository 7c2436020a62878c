# DDPG + HER on our Fetch-like PickAndPlace (docs/her.md). One process standing
# in for N = 16 MPI workers (TD's PickAndPlace setting; TD README.md and
# figures/results.png: ~0.76 success at epoch 20, ~0.9 at 33-35, ~2.7M env steps to 90%).
name: her_pickplace
seed: 1
threads: 1
workers: 2
task: pickplace
her:
  # The shipped policy: 40 epochs (3.2M env steps). Epochs 1-36 were stopped
  # for time at 0.82-0.84 over 1000 episodes; the run resumed with
  # `--set her.epochs=80`, and the stop rule below ended it after epoch 40
  # (evaluations 0.90, 0.91, 0.90): 0.910 over 1000 fresh episodes (docs/her.md).
  epochs: 40
  cycles: 50
  batches: 40
  rollouts_per_cycle: 32
  batch_size: 4096
  # The 16 workers as stand-ins (docs/her.md, "Over MPI ranks"): 2 rollouts,
  # batch 256 and 1250 buffered episodes each, TD's per-worker setting; the
  # same learner in one process or under `mpirun -np 2|4|8|16`. Epochs 1-39
  # were trained in one process before stand-ins existed (one buffer, one
  # batch of 4096); epoch 40 over 2 MPI ranks with 16 stand-ins.
  stand_ins: 16
  test_rollouts: 100
  stop_success: 0.9
  stop_epochs: 3
  # Epochs 1-25 explored from gym's resets alone and stalled at pushing:
  # epoch 24's policy solved 154/162 table goals but 10/138 goals above the
  # table (`ivpost policy eval ... --task pickplace` prints the split). From
  # epoch 26 on, half of the exploration episodes start with the puck grasped,
  # the HER paper's aid for this task (docs/her.md, "Grasped starts").
  grasped_start: 0.5
  grasped_start_from_epoch: 26
output:
  training_dir: policies/training/pickplace
  policy: policies/fetch_pickplace.pt
  final_eval_episodes: 1000
