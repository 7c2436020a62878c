# sbibm's two moons (docs/specs.md, docs/estimators.md): a bimodal, crescent
# posterior. x_o is the simulator at theta* = (0.2, 0.5) (`ivpost simulate`);
# the exact reference: envs/benchmark/reference.h.
name: bench_two_moons
seed: 1
parameters:
  - {name: theta1, low: -1.0, high: 1.0}
  - {name: theta2, low: -1.0, high: 1.0}
simulator: {type: two_moons}
inference:
  rounds: 2
  simulations_per_round: 1000
  flow: {type: nsf}
  condition: {value: [-0.16046725, 0.17499028]}
diagnostics: {enabled: false}
output: {dir: runs}
