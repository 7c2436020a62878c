spec_path: /work/main/experiments/fetchbox_pickplace.yaml
created: 2026-12-15T09:14:13Z
ivpost_version: 0.1.0
