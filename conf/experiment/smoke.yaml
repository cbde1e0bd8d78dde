# @package _global_
# Seconds, for tests: tiny nets, a few iterations, checkpoints and evaluation exercised
env:
  num_envs: 4
  max_steps: 40
collector:
  frames_per_batch: 80
  total_frames: 480
  init_random_frames: 80
algo:
  model_warmup_frames: 240
optim:
  batch_size: 32
  updates_per_iteration: 2
  buffer_size: 10000
  actor_delay_frames: 160
model:
  actor_cells: [32, 32]
  critic_cells: [32, 32]
  world_model_cells: [32, 32]
  tune_instances: 2
  tune_points: 2
exploration:
  anneal_frames: 400
logger:
  eval_every: 2
  eval_instances: 2
  progress: false
checkpoint:
  interval_frames: 160
