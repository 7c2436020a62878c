# DDPG + HER on our Fetch-like Reach (docs/her.md). The sanity check: TD trains
# Reach with 1 worker and n_cycles 10 (TD README.md); it reaches
# ~100% in a few epochs. `ivpost her train experiments/her_reach.yaml`
name: her_reach
seed: 1
threads: 2
workers: 1
task: reach
her:
  epochs: 10
  cycles: 10
  batches: 40
  rollouts_per_cycle: 2
  batch_size: 256
  test_rollouts: 100
  stop_success: 0.95
  stop_epochs: 2
output:
  training_dir: policies/training/reach
  policy: policies/fetch_reach.pt
  final_eval_episodes: 1000
