# python recipes/collect_demos.py task=metaworld/assembly-v3 episodes=30 out=DIR
task: metaworld/assembly-v3
episodes: 30
out: data/${task}
overwrite: false
max_attempts: null    # default: 3 * episodes + 10
seed0: 100000         # demo seeds seed0, seed0+1, ...; evaluation seeds start at 0, so they never overlap
episode_len: null     # default: the env's own (EnvConfig.episode_len)
modalities: [point_cloud, wrist_image, pixels]
progress: true

hydra:
  run:
    dir: ${out}/.hydra_run
  output_subdir: null
  job:
    chdir: false
