# @package _global_
# The paper's budget (section V-A): E = 30 episodes on each of 100 instances, t_max = 500
env:
  num_envs: 100
  max_steps: 500
collector:
  frames_per_batch: 5000
  total_frames: 1500000
  init_random_frames: 10000
optim:
  updates_per_iteration: 50
exploration:
  anneal_frames: 1000000
logger:
  eval_every: 10
  eval_instances: 100
checkpoint:
  interval_frames: 50000
