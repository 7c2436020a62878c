spec_path: /work/main/experiments/kitchen2d_pour.yaml
created: 2026-12-14T22:20:30Z
ivpost_version: 0.1.0
