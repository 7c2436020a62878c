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
  test_rollouts: 100
  stop_success: 0.95
  stop_epochs: 3
output:
  training_dir: policies/training/push
  policy: policies/fetch_push.pt
  final_eval_episodes: 1000
