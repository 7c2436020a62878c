# sbibm's gaussian_linear_uniform in 10-d (docs/specs.md, docs/estimators.md):
# x ~ N(theta, 0.1 I) under U(-1, 1)^10, the posterior a truncated normal.
# x_o is the simulator at theta* = (0.1, 0.2, ..., 1.0) - 0.5 (`ivpost simulate`).
name: bench_gaussian_linear_uniform
seed: 1
parameters:
  - {name: theta1, low: -1.0, high: 1.0}
  - {name: theta2, low: -1.0, high: 1.0}
  - {name: theta3, low: -1.0, high: 1.0}
  - {name: theta4, low: -1.0, high: 1.0}
  - {name: theta5, low: -1.0, high: 1.0}
  - {name: theta6, low: -1.0, high: 1.0}
  - {name: theta7, low: -1.0, high: 1.0}
  - {name: theta8, low: -1.0, high: 1.0}
  - {name: theta9, low: -1.0, high: 1.0}
  - {name: theta10, low: -1.0, high: 1.0}
simulator: {type: gaussian_linear_uniform}
inference:
  rounds: 2
  simulations_per_round: 1000
  condition: {value: [-0.016631559, -0.5431978, -0.25882196, -0.6626522, 0.18468639, 0.08408201, 0.7489015, 0.8251865, -0.019267485, 0.6030534]}
diagnostics: {enabled: false}
output: {dir: runs}
