spec_path: /work/main/experiments/fetchbox_pickplace.yaml
created: 2026-12-15T08:53:01Z
ivpost_version: 0.1.0
