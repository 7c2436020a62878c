# The paper's FetchBox experiment with the pick-and-place policy
# (docs/fetchbox.md): the same theta, prior and budget as fetchbox_push.yaml;
# the policy is sent to a goal above the box (z = 0.58) and, after its 50
# steps, the gripper opens and the scene settles before the puck is judged.
# N = 15 rounds of B = 500 rollouts, r* = 1.
#   ivpost run experiments/fetchbox_pickplace.yaml
base: fetchbox_push.yaml
name: fetchbox_pickplace
simulator:
  policy: policies/fetch_pickplace.pt
  fetchbox:
    task: pickplace
