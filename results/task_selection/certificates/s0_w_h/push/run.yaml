spec_path: /work/main/experiments/fetchbox_push.yaml
created: 2026-12-15T09:48:28Z
ivpost_version: 0.1.0
