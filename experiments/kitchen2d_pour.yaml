# The paper's Kitchen2D-Pouring experiment (docs/kitchen2d.md): theta = s0 =
# (grasp_ratio, rel_x, rel_y, dangle) over the paper's prior box, x = the pour
# reward exp(2 (10 x - 9.5)) - 1 (exactly -1 when the start pose or the
# rotation sweep collides), N = 10 rounds of B = 300 pours, r* = the maximum
# reward seen. The cups are the context of Kitchen2D's stored gp_lse run.
#   ivpost run experiments/kitchen2d_pour.yaml
# Cost: ~1.2 CPU s per pour over the prior (ivpost bench pour); later rounds
# propose mostly feasible, good pours (~3.5 s each), so plan ~1 h on 2 workers.
name: kitchen2d_pour
seed: 1
parameters:
  - {name: grasp_ratio, low: 0.0, high: 1.0}
  - {name: rel_x, low: -10.0, high: 10.0}
  - {name: rel_y, low: 1.0, high: 10.0}
  - {name: dangle, low: 1.5707963267948966, high: 3.141592653589793}
simulator:
  type: kitchen2d_pour
  workers: 2
  kitchen2d:
    target_width: 4.174    # cw1
    target_height: 4.060   # ch1
    source_width: 3.614    # cw2, the grasped cup
    source_height: 4.511   # ch2
    literal: false         # true: the literal port (same x, ~1.7x the cost)
inference:
  rounds: 10
  simulations_per_round: 300
  condition: {rule: max_reward}
  # MAF, the paper's estimator (Sec. 3), which results/ reproduces; a spec
  # that names no type gets NSF (docs/estimators.md, "The default").
  flow: {type: maf}
output: {dir: runs}
