# The paper's default scenario (section V-A): six UAVs, four target areas, 3-5 hazards re-drawn
# every V = 15 steps: the defaults of EnvConfig and torchrl_ctfde.envs.ScenarioConfig. The planning
# mode is the algorithm's (algo.env_mode) in training, the top-level mode in examples/rollout.py.
num_envs: 8
