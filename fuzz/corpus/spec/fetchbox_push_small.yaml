# Quickstart and test variant of fetchbox_push.yaml: 4 rounds of 200 rollouts
# and at most 150 epochs per round (a few minutes on the 2-core machine; see
# docs/fetchbox.md, "Cost"). Same prior, policy and reward.
base: fetchbox_push.yaml
name: fetchbox_push_small
inference:
  rounds: 4
  simulations_per_round: 200
  training: {batch_size: 50, max_epochs: 150, combined_loss: true}
