# @package _global_
# The paper's protocol (Sec. IV-B): 12 observation steps + 16-step chunk, 8 of its actions executed, AdamW 1e-4, batch 96,
# 150 epochs per stage, EMA 0.95, constant LR, 30 demos, 50 evaluation rollouts. The paper's model
# itself: method=colaflow_paper or colaflow_nowrist_paper (docs/architecture.md, "Flow defaults").
env:
  n_obs_steps: 12
executor:
  replan_interval: 8       # execute 8 of the 16 actions, then re-plan
  temporal_ensemble: null  # one chunk open loop
train:
  steps:                   # null: the stage trains default_epochs (a {} would merge into, not replace, the default steps)
    latent: null
    flow: null
    main: null
  default_epochs: 150
  ema_power: null          # the paper's constant EMA 0.95 (ema_decay) and constant learning rate
  lr_schedule: constant
  warmup_steps: 0
  stage_lr:                # null: the paper's one learning rate (lr) for every stage
    flow: null
    latent: null
data:
  episodes: 30
eval:
  episodes: 50
