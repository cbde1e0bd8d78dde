"""Environments: the batched stochastic multi-UAV pathfinding env and its parts."""
from torchrl_ctfde.envs.dynamics import PointMassConfig, PointMassDynamics
from torchrl_ctfde.envs.ifds import TANGENT_FRAMES, ifds_flow, ifds_velocity
from torchrl_ctfde.envs.observation import build_observation, observation_dim, scenario_observation
from torchrl_ctfde.envs.planning import swarm_ifds_command
from torchrl_ctfde.envs.scenario import OBSERVATION_LAYOUTS, ScenarioConfig
from torchrl_ctfde.envs.uav_env import ACTION_HIGH, ACTION_LOW, UAVPathfindingEnv
from torchrl_ctfde.envs.position_command import PositionCommandEnv
from torchrl_ctfde.envs.make import MeanFieldSpec, make_uav_env

__all__ = [
    "ACTION_HIGH",
    "ACTION_LOW",
    "MeanFieldSpec",
    "OBSERVATION_LAYOUTS",
    "PointMassConfig",
    "PointMassDynamics",
    "PositionCommandEnv",
    "ScenarioConfig",
    "TANGENT_FRAMES",
    "UAVPathfindingEnv",
    "build_observation",
    "ifds_flow",
    "ifds_velocity",
    "make_uav_env",
    "observation_dim",
    "scenario_observation",
    "swarm_ifds_command",
]
