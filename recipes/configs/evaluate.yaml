# Seeded evaluation of a trained policy (or of the task's expert); see docs/evaluation.md.
#   python recipes/evaluate.py checkpoint=outputs/colaflow/metaworld/door-open-v3/seed0/checkpoint episodes=50
#   python recipes/evaluate.py policy=expert task=metaworld/door-open-v3 episodes=20
defaults:
  - evaluate_schema        # the keys and types of every setting (colaflow/training/config_schema.py): a misspelt key fails at once
  - _self_
  - override hydra/job_logging: stdout   # no evaluate.log in the working directory

policy: checkpoint         # checkpoint | expert
checkpoint: null           # checkpoint folder (policy=checkpoint)
task: null                 # default: the checkpoint's task (required for policy=expert); another task needs allow_task_mismatch
allow_task_mismatch: false # true: evaluate a checkpoint on a task other than its own (both recorded in results.json)
episodes: 50               # paper: 50 rollouts per task
seed0: 0                   # episode i plays seed seed0 + i (demonstrations use 100000+)
threads: 1                 # torch intra-op threads, fixed for rollouts and latency; recorded
logger: csv                # csv | tensorboard | wandb (offline) | none; aggregated metrics under <out_dir>/logs
device: auto               # auto | cpu | cuda: where the policy computes (auto: CUDA if torch sees a GPU)
out_dir: null              # default: <checkpoint>/../eval, or outputs/eval/expert/<task>

executor:                  # replaces the checkpoint's executor (the run config's executor section); ???: the checkpoint's
  replan_interval: ???     # actions of each chunk executed before the next is predicted, 1-16 (the paper's executor: 8 with temporal_ensemble=null)
  temporal_ensemble: ???   # ACT's weight, a prediction a steps old weighing exp(x*a) (0: plain mean); null: one chunk open loop (the paper)
  snap_gripper: ???        # true: each gripper dim executes the nearer of its two demonstrated levels (the dataset's min / max)

sampling:                  # latent-flow methods: replaces the checkpoint's sampling (method.<key> of its run config); ???: the checkpoint's
  sample_steps: ???        # flow evaluations per chunk, >= 1 (docs/findings.md, "One flow step returns the conditional mean")
  sampler: ???             # euler | consistency: how sample_steps > 1 are taken
  noise_scale: ???         # base-noise scale, >= 0 (0: the deterministic chunk of its mean; docs/findings.md, "One flow step returns the conditional mean")
  candidates: ???          # chunks sampled per re-plan, one of them kept, >= 1 (docs/findings.md, "One flow step returns the conditional mean")
  select: ???              # coherence (continues the executed chunk) | mode (the medoid) | both
  coherence_decay: ???     # coherence's weight ratio of consecutive overlapping steps, in (0, 1]

env:                       # envs.EnvConfig overrides; null keeps the checkpoint's / the default
  episode_len: null
  modalities: null         # e.g. [point_cloud] to time point-cloud preprocessing for the expert
  n_obs_steps: null
  perturbation: null       # e.g. {within: 0.1} or {at_step: 40, within: null}: move the target once (docs/ablations.md)
  protective_stop: null    # true (Franka limits) or {max_acceleration: 13.0, ...}: stop on violent commands

eval:
  num_envs: 1              # >1: episodes in that many worker processes (same per-episode results)
  batch_episodes: 1        # >1: that many episodes in lockstep, one batched policy call per step (docs/evaluation.md)
  success_mode: null       # any | final; default per suite (MetaWorld any, Adroit final)
  latency_calls: 50        # timed chunk-policy calls at batch 1 ...
  latency_warmup: 10       # ... after this many untimed ones
  pcd_steps: 30            # env steps timed for point-cloud preprocessing
  video_episodes: 0        # record the first N episodes
  video_camera: null       # default: the env's `pixels`, else the suite's global camera
  video_size: [256, 256]
  plots: true
  progress: true

hydra:
  run:
    dir: .
  output_subdir: null
  job:
    chdir: false
