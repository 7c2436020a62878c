spec_path: /work/main/experiments/fetchbox_pickplace.yaml
created: 2026-12-15T10:05:33Z
ivpost_version: 0.1.0
