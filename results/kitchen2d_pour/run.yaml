spec_path: /work/main/experiments/kitchen2d_pour.yaml
created: 2026-12-21T02:06:14Z
ivpost_version: 0.1.0
started_spec: |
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
      target_width: 4.174
      target_height: 4.060
      source_width: 3.614
      source_height: 4.511
      literal: false
  inference:
    rounds: 10
    simulations_per_round: 300
    condition:
      rule: max_reward
    flow:
      support: box
  output:
    dir: runs

