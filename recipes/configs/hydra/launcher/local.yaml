# This machine through submitit (hydra-submitit-launcher's submitit_local), each run with the time and GPUs
# of `resources:` in colaflow_offline.yaml. The plugin's own submitit_local stops a run after 60 minutes and
# requeues it (3 times at most), so a run longer than that loses the steps since its last checkpoint each
# hour; resources.timeout_min (minutes, >= 1) sets each run's own limit instead.
# docs/usage.md, "Sweeps".
defaults:
  - submitit_local
  - _self_

timeout_min: ${resources.timeout_min}
gpus_per_node: ${resources.gpus}   # submitit sets CUDA_VISIBLE_DEVICES to this many GPUs (0: none)
