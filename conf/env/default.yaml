# The paper's default scenario (section V-A): six UAVs, four target areas, 3-5 hazards
# re-drawn every V = 15 steps. Scenario constants: torchrl_ctfde.envs.ScenarioConfig.
num_envs: 8
n_uavs: 6
n_targets: 4
n_hazards: [3, 5]
change_interval: 15
mode: null   # the variant's (algo.env_mode) in training; ctpde in examples/rollout.py
dynamics: kinematic
max_steps: 500
seed: 0
