"""Evaluate any planner or trained policy on the same seeded instances (the rows of Tables I and II).

An instance is a seed: ``UAVPathfindingEnv(num_envs=1, seed=s)`` and
``PositionCommandEnv(num_envs=1, seed=s)`` draw the same starts, goals and first hazards, and
re-draw the hazards every ``V`` steps from the same random stream, so every method meets the same
scenes. Each instance is flown once in closed loop until it is done (all UAVs home) or truncated.

Per instance the runner measures:

* ``time`` (the tables' Ti.): for a :class:`~torchrl_ctfde.planners.Planner`, the total wall-clock
  time of its plans for all UAVs over the episode (including every re-plan after a hazard change);
  for a policy, the total time of the policy's forward passes plus the env steps (which contain
  the IFDS flow that turns the policy's parameters into positions; this also counts the reward
  and observation bookkeeping, so it is an upper bound of the policy's planning time);
* the :func:`~torchrl_ctfde.evaluation.episode_metrics` of the episode: ``return_total`` (Re., sum
  over UAVs of their returns), ``return`` (per UAV), ``collisions`` (Co.), ``success``,
  ``path_length``, ``steps``, ``reached_fraction``;
* for planners, the number of plans and of failed UAV plans (start or goal invalid, time budget
  exhausted, no path, planner error), which never stop a table.
"""
from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, Iterable, List, Optional, Sequence

import torch
from tensordict import TensorDictBase
from torchrl.envs.utils import step_mdp

from torchrl_ctfde.deploy.export import LEGACY_SCENARIO, saved_scenario
from torchrl_ctfde.envs.scenario import ScenarioConfig
from torchrl_ctfde.evaluation.metrics import METRIC_NAMES, episode_metrics

__all__ = [
    "InstanceSpec",
    "PolicyMethod",
    "ROW_FIELDS",
    "evaluate",
    "evaluate_instance",
    "load_policy",
    "make_instances",
]

#: Keys of every per-instance row returned by :func:`evaluate_instance`.
ROW_FIELDS = (
    "method", "n_uavs", "V", "seed", "time", *METRIC_NAMES, "n_plans", "failed_plans", "failure_kinds", "error",
)


@dataclass
class InstanceSpec:
    """One seeded evaluation instance.

    Args:
        n_uavs: number of UAVs ``I``.
        change_interval: ``V``, steps between hazard redraws.
        seed: the env's seed (same seed = same instance for every method).
        n_targets: number of target areas (the paper: 4; capped at ``n_uavs``).
        max_steps: truncation.
        dynamics: ``"kinematic"`` or ``"point_mass"``.
        scenario: scenario constants (default ``ScenarioConfig()``).
        n_hazards: ``(k_min, k_max)`` hazards per draw.
        instance: optional ``env.set_instance`` arguments (``start``, ``goal``,
            ``hazard_position``...) replacing the seeded draw of the first scene (scripted
            instances, recorded scenes); the hazard redraws still come from the seed.
    """

    n_uavs: int
    change_interval: int
    seed: int
    n_targets: int = 4
    max_steps: int = 500
    dynamics: str = "kinematic"
    scenario: ScenarioConfig = field(default_factory=ScenarioConfig)
    n_hazards: tuple = (3, 5)
    instance: Optional[Dict[str, Any]] = None

    def env_kwargs(self) -> Dict[str, Any]:
        """Keyword arguments of the env that replays this instance."""
        return dict(
            num_envs=1, n_uavs=self.n_uavs, n_targets=min(self.n_targets, self.n_uavs),
            change_interval=self.change_interval, max_steps=self.max_steps, dynamics=self.dynamics,
            scenario=self.scenario, seed=self.seed, n_hazards=self.n_hazards,
        )

    def first_tensordict(self, env) -> TensorDictBase:
        """The env's first tensordict for this instance (a reset, or the scripted scene)."""
        td = env.reset()
        if self.instance is None:
            return td
        if not hasattr(env, "set_instance"):
            raise ValueError(
                "InstanceSpec.instance (a scripted scene) needs an env with set_instance; "
                f"{type(env).__name__} (a transformed env?) has none."
            )
        return env.set_instance(**self.instance)


def make_instances(
    count: int, n_uavs: int, change_interval: int, base_seed: int = 0, **kwargs
) -> List[InstanceSpec]:
    """``count`` instances with seeds ``base_seed, base_seed + 1, ...``.

    Examples:
        >>> [s.seed for s in make_instances(3, n_uavs=6, change_interval=5, base_seed=10)]
        [10, 11, 12]
    """
    if isinstance(count, bool) or not isinstance(count, int) or count < 1:
        raise ValueError(f"count must be an integer >= 1, got {count!r}.")
    return [InstanceSpec(n_uavs=n_uavs, change_interval=change_interval, seed=base_seed + i, **kwargs) for i in range(count)]


@dataclass
class PolicyMethod:
    """A TensorDict policy writing ``("agents", "action")`` and the env it was trained on.

    Args:
        policy: the policy (e.g. :class:`~torchrl_ctfde.planners.FixedIFDSPolicy` or a trained actor).
        name: name in tables.
        mode: env mode, ``"ctpde"`` or ``"ctfde"``.
        mean_field: wrap the env with the CTFDE mean-field observation (``make_uav_env``).
        env_kwargs: further :func:`~torchrl_ctfde.envs.make.make_uav_env` arguments
            (``weighting``, ``radius``...).
        scenario: :class:`~torchrl_ctfde.envs.ScenarioConfig` fields the policy was trained with
            that the instance's scenario must take (``tangent_frame``, ``observation``).
    """

    policy: Callable[[TensorDictBase], TensorDictBase]
    name: str = "policy"
    mode: str = "ctpde"
    mean_field: bool = False
    env_kwargs: Dict[str, Any] = field(default_factory=dict)
    scenario: Dict[str, Any] = field(default_factory=dict)

    def make_env(self, spec: InstanceSpec, **overrides):
        """The env that flies ``spec`` for this policy (``overrides``: env arguments, e.g. ``num_envs``)."""
        from torchrl_ctfde.envs import UAVPathfindingEnv

        kwargs = {**spec.env_kwargs(), **overrides}
        if self.scenario:  # the policy's own tangent frame / observation layout on the instance's scene
            kwargs["scenario"] = dataclasses.replace(kwargs["scenario"], **self.scenario)
        if not self.mean_field and not self.env_kwargs:
            return UAVPathfindingEnv(mode=self.mode, **kwargs)
        from torchrl_ctfde.envs.make import make_uav_env

        return make_uav_env(mode=self.mode, mean_field=self.mean_field, **self.env_kwargs, **kwargs)


def load_policy(path: str | Path, name: str | None = None) -> PolicyMethod:
    """Loads a trained actor saved as ``{"actor": state_dict, "config": {...}}``.

    ``config`` keys: ``observation_dim`` (required), ``num_cells`` (default ``(256, 256)``),
    ``mode`` (``"ctpde"``/``"ctfde"``), ``mean_field`` (bool, or the ``MeanFieldTransform``
    kwargs ``{"weighting", "radius"}`` as the training's ``actor.pt`` holds them), ``env_kwargs`` (dict for
    ``make_uav_env``, e.g. ``{"weighting": "inverse_distance", "radius": "d_nei"}``), ``name``.
    ``"actor_state_dict"`` or ``"state_dict"`` are accepted for ``"actor"``.

    Args:
        path: checkpoint file.
        name: table name (default ``config["name"]`` or the file stem).

    Raises:
        FileNotFoundError: no such file. ValueError: the file lacks an actor or its config.

    Examples:
        >>> import os, tempfile, torch
        >>> from torchrl_ctfde.modules.actor_critic import make_actor
        >>> actor = make_actor(32, num_cells=(8,))
        >>> path = os.path.join(tempfile.mkdtemp(), "ctpde.pt")
        >>> torch.save({"actor": actor.state_dict(), "config": {"observation_dim": 32, "num_cells": [8]}}, path)
        >>> load_policy(path).name
        'ctpde'
    """
    from torchrl_ctfde.modules.actor_critic import make_actor

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"load_policy: no checkpoint at {str(path)!r}.")
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    if not isinstance(ckpt, dict):
        raise ValueError(f"load_policy: {path} must hold a dict with 'actor' and 'config', got {type(ckpt).__name__}.")
    state = next((ckpt[k] for k in ("actor", "actor_state_dict", "state_dict") if k in ckpt), None)
    cfg = ckpt.get("config")
    if state is None or not isinstance(cfg, dict) or "observation_dim" not in cfg:
        raise ValueError(
            f"load_policy: {path} must hold 'actor' (a state_dict) and 'config' with 'observation_dim', "
            f"got keys {sorted(ckpt)}."
        )
    actor = make_actor(int(cfg["observation_dim"]), num_cells=tuple(cfg.get("num_cells", (256, 256))))
    actor.load_state_dict(state)
    actor.eval()
    mean_field, env_kwargs = cfg.get("mean_field", False), dict(cfg.get("env_kwargs", {}))
    if isinstance(mean_field, dict):  # the training / deployment format: the transform's kwargs
        env_kwargs.update({k: mean_field[k] for k in ("weighting", "radius") if k in mean_field})
        # saved without it: the transform's default of the time, the count over n_uavs - 1
        env_kwargs["mean_field_kwargs"] = {"normalize_count": mean_field.get("normalize_count", True)}
    saved = {**dataclasses.asdict(ScenarioConfig()), **saved_scenario(cfg.get("scenario", {}))}
    return PolicyMethod(
        policy=actor,
        name=name or cfg.get("name", path.stem),
        mode=cfg.get("mode", "ctpde"),
        mean_field=bool(mean_field),
        env_kwargs=env_kwargs,
        scenario={k: saved[k] for k in LEGACY_SCENARIO},
    )


def _as_method(method):
    from torchrl_ctfde.planners.base import Planner

    if isinstance(method, (Planner, PolicyMethod)):
        return method
    if callable(method):
        return PolicyMethod(policy=method, name=type(method).__name__)
    raise TypeError(f"method must be a Planner, a PolicyMethod or a TensorDict policy, got {type(method).__name__}.")


def _method_name(method) -> str:
    return getattr(method, "name", type(method).__name__)


def evaluate_instance(
    method, spec: InstanceSpec, name: str | None = None, return_rollout: bool = False, planner_kwargs=None
):
    """Flies one instance with one method and measures it.

    Args:
        method: a :class:`~torchrl_ctfde.planners.Planner`, a :class:`PolicyMethod` or a TensorDict
            policy (run as a CTPDE-mode :class:`PolicyMethod`).
        spec: the instance.
        name: method name in the row (default the method's ``name``).
        return_rollout: also return the ``[1, T]`` rollout (for plots).
        planner_kwargs: extra :class:`~torchrl_ctfde.planners.PlannerController` arguments.

    Returns:
        a row (keys :data:`ROW_FIELDS`), and the rollout if asked. A method that raises gets a row
        with ``error`` set and NaN metrics instead of stopping the caller.

    Examples:
        >>> from torchrl_ctfde.planners import FixedIFDSPolicy
        >>> row = evaluate_instance(FixedIFDSPolicy(), InstanceSpec(n_uavs=2, change_interval=5, seed=0, max_steps=40))
        >>> row["method"], row["n_uavs"], row["error"], row["time"] > 0
        ('FixedIFDSPolicy', 2, '', True)
    """
    from torchrl_ctfde.planners.base import Planner, PlannerController
    from torchrl_ctfde.envs.position_command import PositionCommandEnv

    method = _as_method(method)
    row: Dict[str, Any] = {
        "method": name or _method_name(method), "n_uavs": spec.n_uavs, "V": spec.change_interval, "seed": spec.seed,
        "time": 0.0, **{k: math.nan for k in METRIC_NAMES}, "n_plans": 0, "failed_plans": 0, "failure_kinds": "",
        "error": "",
    }
    rollout = None
    ctrl = None
    try:
        if isinstance(method, Planner):
            env = PositionCommandEnv(**spec.env_kwargs())
            ctrl = PlannerController(method, env.scenario, **(planner_kwargs or {}))
        else:
            env = method.make_env(spec)
        td = spec.first_tensordict(env)
        steps, elapsed = [], 0.0
        with torch.no_grad():
            for _ in range(spec.max_steps):
                t0 = time.perf_counter()
                if ctrl is not None:
                    td.set(("agents", "position_command"), ctrl(td))
                    td = env.step(td)
                else:
                    td = env.step(method.policy(td))
                    elapsed += time.perf_counter() - t0
                steps.append(td)
                if bool(td.get(("next", "done")).all()):
                    break
                td = step_mdp(
                    td, keep_other=True, exclude_action=False, reward_keys=env.reward_keys,
                    done_keys=env.done_keys, action_keys=env.action_keys,
                )
        rollout = torch.stack(steps, dim=1)
        row.update(episode_metrics(rollout)[0])
        row["time"] = ctrl.planning_time if ctrl is not None else elapsed
        if ctrl is not None:
            row["n_plans"], row["failed_plans"] = ctrl.n_plans, len(ctrl.failures)
            kinds: Dict[str, int] = {}
            for _, _, s in ctrl.failures:
                kinds[s] = kinds.get(s, 0) + 1
            row["failure_kinds"] = ";".join(f"{k}:{v}" for k, v in sorted(kinds.items()))
    except Exception as err:  # one bad instance is a record, not the end of a table
        row["error"] = f"{type(err).__name__}: {err}"
        if ctrl is not None:
            row["time"], row["n_plans"], row["failed_plans"] = ctrl.planning_time, ctrl.n_plans, len(ctrl.failures)
    return (row, rollout) if return_rollout else row


def evaluate(
    method,
    specs: Sequence[InstanceSpec],
    name: str | None = None,
    progress: bool = True,
    planner_kwargs=None,
) -> List[Dict[str, Any]]:
    """:func:`evaluate_instance` on every instance of ``specs`` (with a tqdm bar).

    Examples:
        >>> from torchrl_ctfde.planners import ORCAPlanner
        >>> rows = evaluate(ORCAPlanner(), make_instances(2, n_uavs=2, change_interval=5, max_steps=20), progress=False)
        >>> [r["seed"] for r in rows], rows[0]["n_plans"]
        ([0, 1], 20)
    """
    rows = []
    label = name or _method_name(_as_method(method))
    it: Iterable[InstanceSpec] = specs
    if progress:
        from tqdm.auto import tqdm

        it = tqdm(specs, desc=label, leave=False)
    for spec in it:
        rows.append(evaluate_instance(method, spec, name=label, planner_kwargs=planner_kwargs))
    return rows
