# python examples/rollout.py [mode=ctfde env.n_uavs=6 env.change_interval=15 env.num_envs=8 ...]
defaults:
  - rollout_schema
  - env: default
  - _self_

# (psi, theta, phi) of the fixed IFDS planner: the mid-point of the action box [0.1, 3.0]^3
action: [1.55, 1.55, 1.55]
plot_env: 0
