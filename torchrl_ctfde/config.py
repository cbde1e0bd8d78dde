"""Structured (dataclass) configs behind the hydra entry points, registered in hydra's ConfigStore.

A wrong key or a wrongly typed value fails when hydra composes the config; a value outside its
allowed range fails when the env is built from it (:func:`make_env`), before any work starts.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import List

from omegaconf import DictConfig, OmegaConf

from torchrl_ctfde.envs import PointMassConfig, ScenarioConfig, UAVPathfindingEnv

__all__ = ["EnvConfig", "RolloutConfig", "make_env", "register_configs"]


@dataclass
class EnvConfig:
    """Keyword arguments of :class:`~torchrl_ctfde.envs.UAVPathfindingEnv` as a config node."""

    num_envs: int = 1
    n_uavs: int = 6
    n_targets: int = 4
    n_hazards: List[int] = field(default_factory=lambda: [3, 5])
    change_interval: int = 15
    mode: str = "ctpde"
    dynamics: str = "kinematic"
    max_steps: int = 500
    planner_dropout: float = 0.0
    device: str = "cpu"
    seed: int = 0
    scenario: ScenarioConfig = field(default_factory=ScenarioConfig)
    point_mass: PointMassConfig = field(default_factory=PointMassConfig)


@dataclass
class RolloutConfig:
    """``examples/rollout.py``: roll out the fixed-parameter IFDS planner and plot it."""

    env: EnvConfig = field(default_factory=EnvConfig)
    action: List[float] = field(default_factory=lambda: [1.55, 1.55, 1.55])
    plot_env: int = 0


def make_env(cfg: EnvConfig | DictConfig, **overrides) -> UAVPathfindingEnv:
    """Builds :class:`UAVPathfindingEnv` from an :class:`EnvConfig` (or its hydra node).

    Examples:
        >>> from torchrl_ctfde.config import EnvConfig, make_env
        >>> env = make_env(EnvConfig(num_envs=2, n_uavs=4, n_targets=2))
        >>> env.batch_size, env.n_uavs
        (torch.Size([2]), 4)
    """
    if isinstance(cfg, DictConfig):
        cfg = OmegaConf.to_object(cfg)
    kwargs = {k: getattr(cfg, k) for k in EnvConfig.__dataclass_fields__}
    kwargs["n_hazards"] = tuple(kwargs["n_hazards"])
    if kwargs["dynamics"] != "point_mass":
        kwargs.pop("point_mass")
    kwargs.update(overrides)
    return UAVPathfindingEnv(**kwargs)


def register_configs() -> None:
    """Registers the schemas with hydra's ConfigStore (idempotent)."""
    from hydra.core.config_store import ConfigStore

    cs = ConfigStore.instance()
    cs.store(name="rollout_schema", node=RolloutConfig)
    cs.store(group="env", name="schema", node=EnvConfig)
