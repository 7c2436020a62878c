# Quickstart and test variant of kitchen2d_pour.yaml: 3 rounds of 60 pours
# (~5-10 min on 2 workers). Same prior, cups and reward.
base: kitchen2d_pour.yaml
name: kitchen2d_pour_small
inference:
  rounds: 3
  simulations_per_round: 60
  training: {batch_size: 50}
