# sbibm's SLCP (docs/specs.md, docs/estimators.md): a simple likelihood with a
# four-mode posterior (the signs of theta3 and theta4). x_o is the simulator at
# theta* = (0.7, -0.6, -1.0, 0.8, -0.5) (`ivpost simulate`).
name: bench_slcp
seed: 1
parameters:
  - {name: theta1, low: -3.0, high: 3.0}
  - {name: theta2, low: -3.0, high: 3.0}
  - {name: theta3, low: -3.0, high: 3.0}
  - {name: theta4, low: -3.0, high: 3.0}
  - {name: theta5, low: -3.0, high: 3.0}
simulator: {type: slcp}
inference:
  rounds: 10
  simulations_per_round: 1000
  condition: {value: [1.9123181, -1.3950398, 0.5139885, -1.5548334, 1.28403, -0.8012992, 2.4357798, -0.17076123]}
diagnostics: {enabled: false}
output: {dir: runs}
