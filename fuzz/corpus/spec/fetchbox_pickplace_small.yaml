# Quickstart and test variant of fetchbox_pickplace.yaml: 4 rounds of 200
# rollouts, at most 150 epochs per round. Same prior, policy and reward.
base: fetchbox_pickplace.yaml
name: fetchbox_pickplace_small
inference:
  rounds: 4
  simulations_per_round: 200
  training: {batch_size: 50, max_epochs: 150, combined_loss: true}
