# Run a trained policy on a robot at a fixed rate (docs/deployment.md):
#   python recipes/deploy.py checkpoint=DIR robot=sim task=metaworld/door-open-v3 episodes=3
#   python recipes/deploy.py checkpoint=DIR robot=my_pkg.my_arm:MyArm +robot_kwargs.ip=10.0.0.2 crop_min=[..] crop_max=[..]
checkpoint: null          # checkpoint folder written by training (always read: shapes, modalities, task)
exported: null            # folder of recipes/export_policy.py: run that program instead of the eager policy
robot: sim                # sim (a project task in MuJoCo) | module.path:ClassName of your colaflow.robot.Robot
robot_kwargs: {}          # keyword arguments of your robot class
task: null                # robot=sim: the task (default: the checkpoint's)
episodes: 1
seed0: 0                  # episode i resets with seed seed0 + i
max_steps: 200
control_hz: null          # default: the robot's control_hz
realtime: true            # false: steps back to back (simulation only; latency still measured against the period)
stale_after_s: null       # default: two control periods
action_low: null          # default: the robot's action box; actions are clipped into it
action_high: null
crop_min: null            # world-frame workspace box of the point cloud, metres (robot=sim: the task's own)
crop_max: null
camera: global            # RobotObservation.rgbd entry giving the point cloud
record: true              # write every episode as a dataset under <out>/episodes (trainable)
overwrite: false          # replace an existing <out>/episodes dataset
out: null                 # default: <checkpoint>/../deploy
logger: csv               # csv | tensorboard | wandb (offline) | none; per-step latency under <out>/logs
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
