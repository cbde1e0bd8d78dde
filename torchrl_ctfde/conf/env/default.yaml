# The paper's default scenario (section V-A): six UAVs, four target areas, 3-5 hazards re-drawn
# every V = 15 steps: the defaults of EnvConfig and torchrl_ctfde.envs.ScenarioConfig. The planning
# mode (env.mode) is the variant's (algo.env_mode) in training, ctpde in examples/rollout.py.
num_envs: 8
