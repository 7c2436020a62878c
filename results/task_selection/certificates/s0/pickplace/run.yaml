spec_path: /work/main/experiments/fetchbox_pickplace.yaml
created: 2026-12-20T20:56:51Z
ivpost_version: 0.1.0
started_spec: |
  name: fetchbox_pickplace
  seed: 1
  parameters:
    - {name: x, low: 1.2450000000000001, high: 1.4450000000000001}
    - {name: y, low: 0.59999999999999998, high: 0.68000000000000005}
  simulator:
    type: fetchbox
    policy: ../policies/fetch_pickplace.pt
    workers: 2
    fetchbox:
      task: pickplace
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
      support: box
  output:
    dir: runs

