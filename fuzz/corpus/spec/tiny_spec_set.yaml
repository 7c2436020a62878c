# The spec behind fuzz_checkpoint's SequentialInference and the seeds of
# fuzz/corpus/certificate and fuzz/corpus/checkpoint (fuzz/README.md, "Seeds"):
# two parameters, the in-process linear-Gaussian simulator, the smallest flow
# and two short rounds, so that its certificate and checkpoint are a few KB.
name: fuzz_tiny
seed: 7
parameters:
  - {name: a, low: -1.0, high: 1.0}
  - {name: b, low: -1.0, high: 1.0}
simulator:
  type: linear_gaussian
  linear_gaussian: {noise_std: 0.3}
inference:
  rounds: 2
  simulations_per_round: 20
  condition: {value: [0.1, -0.2]}
  flow: {transforms: 1, hidden: 4, blocks: 0}
  training: {batch_size: 10, atoms: 2, max_epochs: 2}
output: {dir: runs}
#--set
inference.rounds=3
parameters[1].high=2
inference.condition={rule: quantile, quantile: 0.5}
simulator.linear_gaussian.matrix=[[1, 0], [0.5, 1]]
