# An analytic check: x = A theta + b + 0.3 eps. Under this wide box prior the
# posterior at x_o is Gaussian with mean A^-1 (x_o - b) and covariance
# 0.09 (A^T A)^-1, so the certificate can be compared with the truth
# (tests/test_apt.cc does exactly this).
name: linear_gaussian
seed: 1
parameters:
  - {name: a, low: -3.0, high: 3.0}
  - {name: b, low: -3.0, high: 3.0}
simulator:
  type: linear_gaussian
  linear_gaussian: {matrix: [[1.0, 0.5], [0.0, 1.0]], noise_std: 0.3}
inference:
  rounds: 3
  simulations_per_round: 1000
  condition: {value: [0.3, -0.4]}   # x_o = A (0.5, -0.4)
  # MAF, the paper's estimator (Sec. 3), which results/ reproduces; a spec
  # that names no type gets NSF (docs/estimators.md, "The default").
  flow: {type: maf}
output: {dir: runs}
