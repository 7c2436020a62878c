# The paper's FetchBox experiment with the push policy (docs/fetchbox.md):
# theta = s0 + xi, with s0 = the puck's start (x, y) in the documented region
# in front of the box's hole, and xi = its mass, radius (the paper's w),
# half_height (h) and sliding (tangential) friction over the paper's ranges
# (its parameter table). Parameters not in theta keep the policies' training
# puck (simulator.fetchbox.puck; add torsional_friction / rolling_friction
# rows to vary those too). N = 15 rounds of B = 500 rollouts, r* = 1
# (success: the puck rests inside the box).
#   ivpost run experiments/fetchbox_push.yaml
#   ivpost run experiments/fetchbox_push.yaml --set simulator.policy=/path/to/other_push.pt
# The policy file must exist when the spec is read; policies/fetch_push.pt is
# what `ivpost her train experiments/her_push.yaml` exports (docs/her.md).
name: fetchbox_push
seed: 1
parameters:
  - {name: x, low: 1.245, high: 1.445}
  - {name: y, low: 0.60, high: 0.68}
  - {name: mass, low: 1.0, high: 20.0}
  - {name: radius, low: 0.02, high: 0.045}
  - {name: half_height, low: 0.02, high: 0.03}
  - {name: sliding_friction, low: 0.1, high: 1.0}
simulator:
  type: fetchbox
  policy: ../policies/fetch_push.pt
  workers: 2
  fetchbox:
    task: push            # the goal: inside the box on the table
    settle_steps: 20      # then <= 0.8 s with the gripper opened and held still ...
    settle_rest_steps: 3  # ... ending after 3 steps (0.12 s) with the puck at rest
inference:
  rounds: 15
  simulations_per_round: 500
  condition: {value: [1.0]}
  # APT's combined loss (sbi: it "helps prevent density leaking with bounded
  # priors", sbi inference/trainers/npe/npe_c.py): measured on this spec, the share of
  # q(theta | r*) inside the prior stayed ~0.3 in every round, against 4e-4..5e-3
  # from round 3 on with the atomic loss alone (docs/fetchbox.md).
  training: {combined_loss: true}
  # MAF, the paper's estimator (Sec. 3), which results/ reproduces; a spec
  # that names no type gets NSF (docs/estimators.md, "The default").
  flow: {type: maf}
output: {dir: runs}
