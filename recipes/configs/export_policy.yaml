# python recipes/export_policy.py checkpoint=DIR [out=FOLDER]   (docs/deployment.md)
checkpoint: null
out: null          # default: <checkpoint>/../exported
threads: 1
executor:          # replaces the checkpoint's executor in executor.pt2 (the run config's executor section); ???: the checkpoint's
  replan_interval: ???     # actions of each chunk executed before the next is predicted, 1-16
  temporal_ensemble: ???   # ACT's weight (0: plain mean); null: one chunk open loop
  snap_gripper: ???        # true: each gripper dim executes the nearer of its two demonstrated levels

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
