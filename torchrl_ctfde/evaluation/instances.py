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

import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional

import torch
from tensordict import TensorDictBase
from torchrl.envs.utils import step_mdp

from torchrl_ctfde.envs.position_command import PositionCommandEnv
from torchrl_ctfde.envs.scenario import ScenarioConfig
from torchrl_ctfde.envs.uav_env import UAVPathfindingEnv
from torchrl_ctfde.evaluation.metrics import METRIC_NAMES, episode_metrics
from torchrl_ctfde.evaluation.runner import reset_scene
from torchrl_ctfde.planners.base import Planner, PlannerController
from torchrl_ctfde.policy_spec import POLICY_SCENARIO_FIELDS, PolicySpec, make_policy_env, read_actor_file

__all__ = [
    "InstanceSpec",
    "PolicyMethod",
    "ROW_FIELDS",
    "as_method",
    "evaluate_instance",
    "load_actor_checkpoint",
    "make_instances",
    "method_name",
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
        instance: optional :func:`~torchrl_ctfde.evaluation.reset_scene` arguments (``start``,
            ``goal``, ``hazard_position``...) replacing the seeded draw of the first scene
            (scripted instances, recorded scenes); the hazard redraws still come from the seed.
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
        """The env's first tensordict for this instance (a reset, or the scripted scene through ``reset``)."""
        if self.instance is None:
            return env.reset()
        return reset_scene(env, **self.instance, seeds=[self.seed] * env.batch_size.numel())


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
    """A TensorDict policy writing ``("agents", "action")`` and the env it flies in.

    Args:
        policy: the policy (e.g. :class:`~torchrl_ctfde.planners.FixedIFDSPolicy` or a trained actor).
        name: name in tables.
        mode: env mode, ``"ctpde"`` or ``"ctfde"``, of a policy without ``spec``.
        spec: a trained actor's :class:`~torchrl_ctfde.policy_spec.PolicySpec`: its env is
            :func:`~torchrl_ctfde.policy_spec.make_policy_env` of the spec on the instance (the
            policy's mode, tangent frame, observation layout and mean field; the instance's scene).
        policy_scenario: for a policy without ``spec``, the
            :data:`~torchrl_ctfde.policy_spec.POLICY_SCENARIO_FIELDS` it flies with in place of the
            instance's (e.g. ``{"ifds_margin": 0.15}`` for a constant tuned with that margin).

    Raises:
        ValueError: ``policy_scenario`` names a field that belongs to the instance, or is given
            beside ``spec`` (a trained actor's fields come from its spec).

    Examples:
        >>> from torchrl_ctfde.planners import FixedIFDSPolicy
        >>> method = PolicyMethod(FixedIFDSPolicy(), mode="ctfde", policy_scenario={"ifds_margin": 0.1})
        >>> method.make_env(InstanceSpec(n_uavs=2, change_interval=5, seed=0)).scenario.ifds_margin
        0.1
    """

    policy: Callable[[TensorDictBase], TensorDictBase]
    name: str = "policy"
    mode: str = "ctpde"
    spec: Optional[PolicySpec] = None
    policy_scenario: Optional[Dict[str, Any]] = None

    def __post_init__(self) -> None:
        if self.policy_scenario:
            bad = sorted(set(self.policy_scenario) - set(POLICY_SCENARIO_FIELDS))
            if bad:
                raise ValueError(f"PolicyMethod: policy_scenario may set only {POLICY_SCENARIO_FIELDS}, got {bad}.")
            if self.spec is not None:
                raise ValueError("PolicyMethod: give policy_scenario only for a policy without spec "
                                 "(a trained actor flies its spec's scenario fields).")

    def make_env(self, spec: InstanceSpec, **overrides):
        """The env that flies ``spec`` for this policy (``overrides``: env arguments, e.g. ``num_envs``)."""
        kwargs = {**spec.env_kwargs(), **overrides}
        if self.spec is None:
            if self.policy_scenario:
                kwargs["scenario"] = replace(kwargs["scenario"], **self.policy_scenario)
            return UAVPathfindingEnv(mode=self.mode, **kwargs)
        return make_policy_env(self.spec, **kwargs)


def load_actor_checkpoint(path: str | Path, name: str | None = None) -> PolicyMethod:
    """Loads a trained actor file (``actor.pt``: ``{"actor": state_dict, "config": PolicySpec dict}``).

    The config is read by :meth:`~torchrl_ctfde.policy_spec.PolicySpec.from_config`, which
    converts the older forms (a ``mean_field`` flag with ``env_kwargs``, a scenario saved before
    the tangent frame and observation layout existed);
    :func:`~torchrl_ctfde.policy_spec.convert_actor_file` rewrites such a file in today's form.
    ``"actor_state_dict"`` or ``"state_dict"`` are accepted for ``"actor"``.

    Args:
        path: the actor file.
        name: table name (default ``config["name"]`` or the file stem).

    Raises:
        FileNotFoundError: no such file. ValueError: the file lacks an actor or its config, the
        config is inconsistent (the field named, and how to convert), or the weights are of
        another observation layout than the config's or do not fit its actor
        (:meth:`~torchrl_ctfde.policy_spec.PolicySpec.load_actor`).

    Examples:
        >>> import os, tempfile, torch
        >>> from torchrl_ctfde.modules.actor_critic import make_actor
        >>> actor = make_actor(32, num_cells=(8,))
        >>> path = os.path.join(tempfile.mkdtemp(), "ctpde.pt")
        >>> torch.save({"actor": actor.state_dict(), "config": {"observation_dim": 32, "num_cells": [8], "mode": "ctpde"}}, path)
        >>> method = load_actor_checkpoint(path)
        >>> method.name, method.spec.mode, method.spec.n_observed_hazards
        ('ctpde', 'ctpde', 5)
    """
    path = Path(path)
    state, spec = read_actor_file(path)
    if name is None:
        name = spec.name if spec.name != "policy" else path.stem
    actor = spec.load_actor(state, source=f"load_actor_checkpoint: {path}")  # weights of another layout refused
    return PolicyMethod(policy=actor, name=name, mode=spec.mode, spec=spec)


def as_method(method):
    """What :func:`evaluate_instance` flies for ``method``.

    A :class:`~torchrl_ctfde.planners.Planner` or a :class:`PolicyMethod` as it is; a TensorDict
    policy as a CTPDE-mode :class:`PolicyMethod` named after its class.
    """
    if isinstance(method, (Planner, PolicyMethod)):
        return method
    if callable(method):
        return PolicyMethod(policy=method, name=type(method).__name__)
    raise TypeError(f"method must be a Planner, a PolicyMethod or a TensorDict policy, got {type(method).__name__}.")


def method_name(method) -> str:
    """The name of ``method`` in rows: the ``name`` of :func:`as_method` ``(method)``, else its class name."""
    method = as_method(method)
    return getattr(method, "name", type(method).__name__)


def evaluate_instance(
    method, spec: InstanceSpec, name: str | None = None, return_rollout: bool = False, planner_kwargs=None,
    raise_errors: bool = False,
):
    """Flies one instance with one method and measures it.

    Args:
        method: a :class:`~torchrl_ctfde.planners.Planner`, a :class:`PolicyMethod` or a TensorDict
            policy (run as a CTPDE-mode :class:`PolicyMethod`).
        spec: the instance.
        name: method name in the row (default the method's ``name``).
        return_rollout: also return the ``[1, T]`` rollout (for plots).
        planner_kwargs: extra :class:`~torchrl_ctfde.planners.PlannerController` arguments.
        raise_errors: re-raise an exception of the method or env (tests, debugging) instead of
            recording it in the row.

    Returns:
        a row (keys :data:`ROW_FIELDS`), and the rollout if asked. A method that raises gets a row
        with ``error`` set and NaN metrics instead of stopping the caller (unless ``raise_errors``).

    Examples:
        >>> from torchrl_ctfde.planners import FixedIFDSPolicy
        >>> row = evaluate_instance(FixedIFDSPolicy(), InstanceSpec(n_uavs=2, change_interval=5, seed=0, max_steps=40))
        >>> row["method"], row["n_uavs"], row["error"], row["time"] > 0
        ('FixedIFDSPolicy', 2, '', True)
    """
    method = as_method(method)
    row: Dict[str, Any] = {
        "method": name or method_name(method), "n_uavs": spec.n_uavs, "V": spec.change_interval, "seed": spec.seed,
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
        if raise_errors:
            raise
        row["error"] = f"{type(err).__name__}: {err}"
        if ctrl is not None:
            row["time"], row["n_plans"], row["failed_plans"] = ctrl.planning_time, ctrl.n_plans, len(ctrl.failures)
    return (row, rollout) if return_rollout else row
