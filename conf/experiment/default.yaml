# @package _global_
# The README's main training run: CTFDE-MPC on U6/V15, a few minutes on a 2-core machine
env:
  num_envs: 16
  max_steps: 300
collector:
  frames_per_batch: 1600
  total_frames: 96000
  init_random_frames: 3200
algo:
  batch_size: 128
  updates_per_iteration: 32
  noise_anneal_frames: 40000
