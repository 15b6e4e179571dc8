# python recipes/collect_demos.py task=metaworld/assembly-v3 episodes=30 out=DIR
task: metaworld/assembly-v3
episodes: 30
out: data/${task}
overwrite: false
max_attempts: null    # default: 3 * episodes + 10
seed0: 100000         # demo seeds seed0, seed0+1, ...; evaluation seeds start at 0, so they never overlap
episode_len: null     # default: the env's own (EnvConfig.episode_len)
modalities: [point_cloud, wrist_image, pixels]
n_points: 512         # cloud points after farthest point sampling (a training run's env.n_points must match)
focus_points: 0       # of them, sampled within focus_radius (m) of the gripper (a run's env.focus_points must match)
focus_radius: 0.1
action_noise: 0.0     # > 0: disturbed demonstrations (DART): the env runs expert + noise (std, half-box units), the label stays the expert's
noise_hold: 8         # steps each noise draw is held (a chunk policy errs by a bias over its executed chunk)
progress: true
logger: none          # csv | tensorboard | wandb (offline): counts under <out>_logs

defaults:
  - override hydra/job_logging: none
  - override hydra/hydra_logging: none
  - _self_

hydra:
  run:
    dir: .             # write nothing into out= but the dataset itself
  output_subdir: null
  job:
    chdir: false
