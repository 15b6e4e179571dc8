# python recipes/export_policy.py checkpoint=DIR [out=FOLDER]   (docs/deployment.md)
checkpoint: null
out: null          # default: <checkpoint>/../exported
threads: 1

defaults:
  - override hydra/job_logging: none
  - override hydra/hydra_logging: none
  - _self_

hydra:
  run:
    dir: .
  output_subdir: null
  job:
    chdir: false
