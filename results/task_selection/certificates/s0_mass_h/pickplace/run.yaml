spec_path: /work/main/experiments/fetchbox_pickplace.yaml
created: 2026-12-15T09:38:24Z
ivpost_version: 0.1.0
