# @package _global_
# The README's main training run: CTFDE-MPC on U6/V15, 96,000 env steps on a 2-core machine
env:
  num_envs: 16
  max_steps: 300
collector:
  total_frames: 96000
optim:
  updates_per_iteration: 32
