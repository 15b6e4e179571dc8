# @package _global_
# The paper's protocol (Sec. IV-B): 12 observation steps + 16-step chunk, AdamW 1e-4, batch 96,
# 150 epochs per stage, EMA 0.95, 30 demos, 50 evaluation rollouts.
env:
  n_obs_steps: 12
train:
  steps: {}
  default_epochs: 150
data:
  episodes: 30
eval:
  episodes: 50
