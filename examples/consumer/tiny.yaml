# The example's experiment: the analytic linear-Gaussian check of
# experiments/linear_gaussian.yaml, shrunk to two rounds of 500 simulations and
# a small flow so that it runs in seconds. The posterior mean is near
# A^-1 (x_o - b) = (0.5, -0.4).
name: consumer_tiny
seed: 1
parameters:
  - {name: a, low: -3.0, high: 3.0}
  - {name: b, low: -3.0, high: 3.0}
simulator:
  type: linear_gaussian
  linear_gaussian: {matrix: [[1.0, 0.5], [0.0, 1.0]], noise_std: 0.3}
inference:
  rounds: 2
  simulations_per_round: 500
  condition: {value: [0.3, -0.4]}
  flow: {transforms: 3, hidden: 32, blocks: 1}
  training: {max_epochs: 200}
output: {dir: runs}
