spec_path: /work/main/experiments/fetchbox_push.yaml
created: 2026-12-21T12:47:58Z
ivpost_version: 0.2.0
started_spec: |
  name: fetchbox_push
  seed: 2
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
    workers: 1
    fetchbox:
      task: push
      settle_steps: 20
      settle_rest_steps: 3
  inference:
    rounds: 15
    simulations_per_round: 500
    condition:
      value: [1.0]
    training:
      combined_loss: true
    flow:
      type: nsf
      support: box
  output:
    dir: runs
  diagnostics:
    enabled: false

