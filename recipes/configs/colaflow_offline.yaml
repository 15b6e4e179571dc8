# The main job: python recipes/colaflow_offline.py  (collect demos if absent -> train -> evaluate)
# Any method of the project: method=dp3 | flowpolicy | vqflow | colaflow_nowrist | ...
# The paper's full protocol: +preset=paper
# A sweep over a task suite (docs/usage.md, "Sweeps"):
#   python recipes/colaflow_offline.py -m hydra/launcher=local suite=quick method=colaflow_nowrist,dp3 seed=0,1,2
defaults:
  - run_schema               # the keys and types of every setting (colaflow/training/config_schema.py): a misspelt key fails at once
  - method: colaflow_nowrist   # the paper's simulation protocol uses no wrist camera (Table I); method=colaflow adds it
  - _self_
  - suite: null              # suite=quick | paper37 (recipes/configs/suite/): the tasks of a sweep, with their groups
  - override hydra/job_logging: stdout   # no log file: hydra makes no folder before the settings are checked

task: metaworld/door-open-v3   # a simulated task (envs.list_tasks()); with data.dir=DIR given: the dataset's own task (and episode count) unless set
seed: 0
threads: 1                 # torch intra-op threads (fixed, recorded in results; eval workers run 1 each)
device: auto               # auto | cpu | cuda: training, evaluation and latency (auto: CUDA if torch sees a GPU)
out: outputs/${method.id}/${task}/seed${seed}
logger: csv                # csv | tensorboard | wandb (offline) | none; files under ${out}/logs

executor:                  # how the predicted chunks become actions; recorded in the checkpoint (docs/findings.md, "Temporal ensembling of the chunks")
  replan_interval: 1       # actions of each 16-step chunk executed before the next is predicted, 1-16 (paper: 8; +preset=paper)
  temporal_ensemble: 0.0   # ACT's weight: each step executes the mean of the chunks covering it, a prediction a steps old weighing exp(x*a) (0: plain mean); null: one chunk open loop (paper)
  snap_gripper: false      # true: each gripper dim executes the nearer of its two demonstrated levels (the dataset's min / max), switching at their midpoint

env:
  n_obs_steps: 2           # observation frames the policy reads, >= 1 (paper: 12, +preset=paper; DP3's default 2)
  episode_len: null        # steps per episode, >= 1; null: the task's default
  n_points: 512            # cloud points after farthest point sampling, >= 1 (DP3: 512); demos, probes and evaluation use it
  focus_points: 0          # of them, 0 to n_points sampled within focus_radius of the gripper (docs/pointcloud.md "Focus"); 0: plain FPS (DP3)
  focus_radius: 0.1        # metres, > 0

data:
  dir: data/${task}        # the demonstrations (collected there when absent)
  episodes: 30             # expert demonstrations per task, >= 1 (paper: 30)
  seed0: 100000            # demonstration i plays seed seed0 + i (evaluation seeds start at 0)
  max_attempts: null       # expert episodes tried, >= episodes; null: 3 * episodes + 10
  val_fraction: 0.1        # held-out share of the episodes, in [0, 1) (stage-1 reconstruction MSE)
  action_noise: 0.0        # >= 0: std of the noise added to the executed expert action, a fraction of half the action box (DART; docs/findings.md, "Shelf-place is held back by how the flow generalises over puck placements"); paper: 0
  noise_hold: 8            # steps each noise draw is held, >= 1
  overwrite: false         # true: collect again over an existing dataset

train:
  lr: 1.0e-4               # AdamW learning rate, > 0 (paper: 1e-4)
  weight_decay: 1.0e-6
  batch_size: 96           # >= 1 (paper: 96)
  ema_decay: 0.95          # in [0, 1): the constant EMA of the paper (with ema_power: null)
  default_epochs: 150      # epochs of a stage that steps and epochs leave unset (paper: 150)
  epochs: {}               # per stage (latent, flow, main), >= 0; used where steps is unset
  steps:                   # optimiser steps per stage, >= 0; the CPU budget of the default run (+preset=paper: 150 epochs per stage)
    latent: 4000           # the action VAE
    flow: 1500             # the latent flow (CoLA-Flow, VQ-Flow)
    main: 1500             # the one stage of the chunk denoisers (DP3, DP, Flow Policy, ...)
  grad_clip: 10.0          # gradient-norm clip, > 0
  amp: false               # bf16 autocast of forward and loss: CUDA, or a CPU with bf16 instructions (benchmarks/train_speed.py times both)
  ema_power: 0.75          # warm-up EMA of the diffusion/flow reference recipes; null: constant ema_decay (paper)
  ema_max: 0.9999          # the warm-up EMA's ceiling
  lr_schedule: cosine      # cosine with warm-up (reference recipes) | constant (paper)
  warmup_steps: 100        # >= 0
  stage_lr:                # per-stage learning rate, > 0; null: lr
    flow: 1.0e-3           # the latent flow's stage (CoLA-Flow, VQ-Flow); docs/findings.md, "The flow stage needs learning rate 1e-3"
    latent: 1.0e-3         # the action VAE (also RDP's); docs/findings.md, "The VAE stage needs learning rate 1e-3"
  budget_s: null           # training-time budget over all stages, > 0 (equal-time comparisons; probes excluded); null: the steps
  budget_clock: wall       # wall | cpu (process CPU seconds: fair on a machine other jobs share, threads=1)
  curve:                   # learning curve: EMA weights probed during the last stage
    episodes: 0            # closed-loop episodes per point, >= 0 (0: off)
    every_steps: 0         # a point every that many optimiser steps (0: off)
    every_s: 0             # a point every that many training seconds (0: off)
    seed0: 10000           # probe seeds, disjoint from the final evaluation's (eval.seed0)
  augment:
    scene_shift: 0.0       # metres, in [0, 0.5): shift cloud + agent together in x/y per training sample (end-effector-delta tasks only; docs/findings.md, "Shelf-place is held back by how the flow generalises over puck placements"); 0: off
  checkpoint_every: 500    # optimiser steps between checkpoints, >= 1
  log_every: 50            # optimiser steps between logged losses
  resume: true             # resume out/checkpoint when it is this run (docs/reliability.md)

eval:
  episodes: 50             # seeded closed-loop episodes, >= 1 (paper: 50); a task without a simulator plays none (0) and is scored on held-out episodes
  seed0: 0                 # episode i plays seed seed0 + i
  num_envs: 2              # worker processes, >= 1 (the same per-episode results as one)
  batch_episodes: 1        # >= 1: episodes stepped in lockstep, one batched policy call per step (per worker); 1: one at a time
  video_episodes: 0        # record the first N episodes, 0 to episodes
  latency_calls: 50        # timed chunk-policy calls at batch 1, >= 1
  progress: true           # a progress bar

skip_finished: true         # a run whose out/results.json exists and matches this config is not redone (sweeps resume)

sweep:                      # multirun (-m) only
  dir: outputs/sweeps/${oc.select:suite.name,multirun}   # every multirun writes out=<dir>/<method>/<task>/seed<seed> (unless out= is given)
  max_parallel: 2           # runs at once (hydra's sweeper batches); null on a cluster (the launcher's array_parallelism limits)

resources:                  # per run, read by hydra/launcher=local|slurm (recipes/configs/hydra/launcher/)
  cpus: 1
  gpus: 0
  mem_gb: 8
  timeout_min: 720

hydra:
  run:
    dir: .                 # nothing is created before validation (docs/reliability.md); out= is locked by the run
  callbacks:
    record_launch:         # every multirun's config kept in <sweep.dir>/launches/ (the report's expected runs)
      _target_: colaflow.eval.sweep.RecordLaunch
  sweep:
    dir: ${sweep.dir}
    subdir: ${method.id}/${task}/seed${seed}/hydra
  sweeper:
    max_batch_size: ${sweep.max_parallel}
  output_subdir: null
  job:
    chdir: false
