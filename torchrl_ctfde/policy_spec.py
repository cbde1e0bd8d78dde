"""One description of a policy from training to deployment: :class:`PolicySpec` and :func:`make_policy_env`.

A trained actor is only usable with the observation it was trained on: the env's planning mode,
the scenario (tangent frame and observation layout included), the hazard slots of the
observation, for CTFDE the mean field's radius, weighting and count scale
(:class:`~torchrl_ctfde.envs.MeanFieldSpec`, re-exported here) and, for the neighbour-set layout,
the number of neighbour slots. The training
loop writes a :class:`PolicySpec` into every actor file (``actor.pt``'s ``"config"``), the export
writes the same into every ``.pt2``, and every consumer (training, evaluation, tables,
deployment runtimes) builds its env or observation from it through :func:`make_policy_env`,
:meth:`PolicySpec.mean_field_transform` or :meth:`PolicySpec.neighbour_set_transform`, and its
actor through :meth:`PolicySpec.load_actor`, so they cannot disagree.

The dict form (:meth:`PolicySpec.to_config`, JSON-safe) is what files hold. Older actor files
convert on load (:meth:`PolicySpec.from_config`): ``mean_field: true/false`` with ``env_kwargs``
(``{"weighting", "radius": "d_nei" | float}``) becomes the mean-field settings, a scenario saved
before ``tangent_frame`` / ``observation`` existed gets the world frame and absolute layout it was
trained with, a missing ``n_observed_hazards`` is inferred from ``observation_dim``, and a missing
``neighbours`` is ``0`` (the neighbour-set layout did not exist).
"""
from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass
from typing import Any, Mapping, Optional, Tuple

import torch

from torchrl_ctfde.envs.make import MeanFieldSpec, make_uav_env
from torchrl_ctfde.envs.scenario import ScenarioConfig
from torchrl_ctfde.envs.uav_env import ACTION_HIGH, ACTION_LOW
from torchrl_ctfde.modules.actor_critic import make_actor
from torchrl_ctfde.modules.set_actor import make_neighbour_set_actor
from torchrl_ctfde.transforms.neighbour_set import NeighbourSetTransform
from torchrl_ctfde.validation import MODES, check_choice, check_number, require

__all__ = [
    "ADDED_SINCE_LEGACY",
    "LEGACY_SCENARIO",
    "MeanFieldSpec",
    "POLICY_SCENARIO_FIELDS",
    "PolicySpec",
    "convert_actor_file",
    "make_policy_env",
    "observation_dim",
    "read_actor_file",
    "saved_scenario",
]

#: What a saved scenario without ``tangent_frame`` / ``observation`` (an actor saved before they
#: existed) was trained with.
LEGACY_SCENARIO = {"tangent_frame": "world", "observation": "absolute"}

#: Scenario fields added after :data:`LEGACY_SCENARIO`'s; a file without them gets their defaults.
ADDED_SINCE_LEGACY = ("ifds_margin",)

#: Scenario fields that belong to the policy, not to the instance it flies: how its actions are
#: planned (the tangent frame, the IFDS clearance) and what it observes.
POLICY_SCENARIO_FIELDS = ("tangent_frame", "observation", "ifds_margin")


def saved_scenario(scenario: Mapping[str, Any]) -> dict:
    """A scenario dict as a policy was trained with it.

    A complete scenario saved before ``tangent_frame`` and ``observation`` existed (every other
    :class:`~torchrl_ctfde.envs.ScenarioConfig` field present, those two absent) was trained with
    :data:`LEGACY_SCENARIO`: it gets those values, not today's defaults. A partial dict (``{}``,
    ``{"rho_o": 0.6}``) means today's defaults for what it leaves out.

    Examples:
        >>> import dataclasses
        >>> from torchrl_ctfde.envs import ScenarioConfig
        >>> old = {k: v for k, v in dataclasses.asdict(ScenarioConfig()).items() if k not in ("tangent_frame", "observation")}
        >>> saved_scenario(old)["tangent_frame"], saved_scenario({}).get("tangent_frame", "default")
        ('world', 'default')
    """
    scenario = dict(scenario)
    older = [f.name for f in dataclasses.fields(ScenarioConfig)
             if f.name not in LEGACY_SCENARIO and f.name not in ADDED_SINCE_LEGACY]
    if all(k in scenario for k in older) and not any(k in scenario for k in LEGACY_SCENARIO):
        scenario.update(LEGACY_SCENARIO)
    return scenario


def observation_dim(n_observed_hazards: int, mean_field: Optional[MeanFieldSpec]) -> int:
    """Width of the actor's input: ``12 + 4 k`` per UAV, twice that plus the count with the mean field.

    Examples:
        >>> observation_dim(5, None), observation_dim(5, MeanFieldSpec(radius=2.0))
        (32, 65)
    """
    base = 12 + 4 * int(n_observed_hazards)
    if mean_field is None:
        return base
    return 2 * base + int(bool(mean_field.count_feature))


@dataclass
class PolicySpec:
    """Everything needed to rebuild a trained actor and the observation it reads.

    Args:
        observation_dim: the actor's input width (checked against the other fields).
        num_cells: the actor's hidden widths.
        mode: env planning mode, ``"ctfde"`` or ``"ctpde"``.
        mean_field: the mean-field settings, or ``None`` (CTPDE, Dec-DDPG: the plain observation).
        scenario: the :class:`~torchrl_ctfde.envs.ScenarioConfig` the policy was trained in
            (tangent frame and observation layout included).
        n_observed_hazards: hazard slots of the per-UAV observation.
        name: a label (the variant name in training files, the method name in tables).
        action_center: ``None`` (the actor's ``tanh`` spans the action box) or the reference
            action of a residual actor, ``clamp(a0 + residual_scale tanh(h(z)))``
            (:class:`~torchrl_ctfde.modules.actor_critic.ResidualHead`).
        residual_scale: the residual actor's largest move from ``action_center``.
        shield_radius: ``0`` or, for a residual actor, the distance to the nearest other UAV
            under which a UAV flies ``action_center`` itself
            (:class:`~torchrl_ctfde.modules.shield.ProximityShield`); at most the scenario's
            ``d_nei``, so a UAV decides it from its neighbours' broadcast positions.
        neighbours: ``0`` (the actor reads ``("agents", "observation")`` alone) or ``k >= 1``, the
            neighbour-set layout: the actor also reads the ``k`` nearest other UAVs within
            ``d_nei`` and its path-length share
            (:class:`~torchrl_ctfde.transforms.NeighbourSetTransform`), through the size-free
            :func:`~torchrl_ctfde.modules.make_neighbour_set_actor`. ``observation_dim`` stays the
            width of ``("agents", "observation")``, the mean-field extension included when
            ``mean_field`` is also given (both layouts together are allowed). The set actor has
            no residual head: ``action_center`` (hence ``shield_radius``) must be left out.

    Examples:
        >>> from torchrl_ctfde.policy_spec import MeanFieldSpec, PolicySpec, make_policy_env
        >>> spec = PolicySpec(observation_dim=65, num_cells=(256, 256), mean_field=MeanFieldSpec(radius=2.0))
        >>> env = make_policy_env(spec, num_envs=2, n_uavs=6, seed=0)
        >>> env.observation_spec["agents", "observation"].shape[-1], env.transform[0].radius
        (65, 2.0)
        >>> PolicySpec.from_config(spec.to_config()) == spec
        True

        The neighbour-set layout: the same observation, plus the 4 nearest UAVs and the path share.

        >>> spec = PolicySpec(observation_dim=32, num_cells=(32,), neighbours=4)
        >>> env = make_policy_env(spec, num_envs=2, n_uavs=6, seed=0)
        >>> env.observation_spec["agents", "neighbour_set"].shape, spec.make_actor().in_keys[1:]
        (torch.Size([2, 6, 4, 7]), [('agents', 'neighbour_set'), ('agents', 'path_share')])
    """

    observation_dim: int
    num_cells: Tuple[int, ...] = (256, 256)
    mode: str = "ctfde"
    mean_field: Optional[MeanFieldSpec] = None
    scenario: Any = None
    n_observed_hazards: Optional[int] = None
    name: str = "policy"
    action_center: Optional[Tuple[float, ...]] = None
    residual_scale: float = 0.75
    shield_radius: float = 0.0
    neighbours: int = 0

    def __post_init__(self):
        if self.scenario is None:
            self.scenario = ScenarioConfig()
        elif isinstance(self.scenario, Mapping):
            try:
                self.scenario = ScenarioConfig(**saved_scenario(self.scenario))
            except TypeError as err:
                raise ValueError(f"policy scenario does not fit ScenarioConfig: {err}") from err
        if isinstance(self.mean_field, Mapping):
            self.mean_field = MeanFieldSpec(**self.mean_field)
        obs, cells, mf = self.observation_dim, self.num_cells, self.mean_field
        require(isinstance(obs, int) and not isinstance(obs, bool) and obs >= 12, "observation_dim", "an int >= 12", obs)
        require(isinstance(cells, (list, tuple)) and all(isinstance(c, int) and c > 0 for c in cells), "num_cells",
                "a list of positive ints", cells)
        self.num_cells = tuple(cells)
        check_choice("mode", self.mode, MODES)
        if self.action_center is not None:
            center = tuple(float(c) for c in self.action_center)
            require(len(center) == 3 and all(ACTION_LOW <= c <= ACTION_HIGH for c in center), "action_center",
                    f"three values in [{ACTION_LOW}, {ACTION_HIGH}] or None", self.action_center)
            self.action_center = center
        self.residual_scale = check_number("residual_scale", self.residual_scale, 0, low_open=True)
        self.shield_radius = check_number("shield_radius", self.shield_radius, 0, self.scenario.d_nei)
        require(not self.shield_radius or self.action_center is not None, "shield_radius",
                "0 unless action_center is given (the action flown near another UAV)", self.shield_radius)
        k = self.neighbours
        require(isinstance(k, int) and not isinstance(k, bool) and k >= 0, "neighbours",
                "an int >= 0 (0: no neighbour set; k: the k nearest UAVs within d_nei)", k)
        require(not k or self.action_center is None, "action_center",
                f"None with neighbours={k} (the neighbour-set actor has no residual head)", self.action_center)
        if self.n_observed_hazards is None:
            extra = 0 if mf is None else int(bool(mf.count_feature))
            slots = ((obs - extra) / (1 if mf is None else 2) - 12) / 4
            if not (slots >= 0 and float(slots).is_integer()):
                raise ValueError(
                    f"observation_dim={obs} is not 12 + 4 k"
                    + (f" extended by the mean field (2 (12 + 4 k) + {extra})" if mf is not None else "")
                    + "; give n_observed_hazards or fix the dimension."
                )
            self.n_observed_hazards = int(slots)
        k = self.n_observed_hazards
        require(isinstance(k, int) and not isinstance(k, bool) and k >= 0, "n_observed_hazards", "an int >= 0", k)
        expected = observation_dim(k, self.mean_field)
        if expected != obs:
            raise ValueError(
                f"observation_dim={obs} does not match n_observed_hazards={k} and mean_field={self.mean_field!r} "
                f"(expected {expected})."
            )

    # ------------------------------------------------------------------ file form
    def to_config(self) -> dict:
        """The JSON-safe dict written into actor files and exported policies."""
        # "name" first, then the fields in their order (the nested dataclasses as dicts)
        return json.loads(json.dumps({"name": self.name, **dataclasses.asdict(self)}))

    @classmethod
    def from_config(cls, config: Mapping[str, Any], *, name: Optional[str] = None) -> "PolicySpec":
        """A spec from a file's ``"config"`` dict, today's form or an older one (module docstring).

        Raises:
            ValueError: a missing or inconsistent field, named in the message.
        """
        if not isinstance(config, Mapping):
            raise ValueError(f"checkpoint['config'] must be a dict, got {type(config).__name__}.")
        for key in ("observation_dim", "num_cells"):
            if key not in config:
                raise ValueError(f"checkpoint['config'] is missing {key!r} (has {sorted(config)}).")
        known = {"name", "observation_dim", "num_cells", "mode", "mean_field", "scenario", "n_observed_hazards",
                 "action_center", "residual_scale", "shield_radius", "neighbours", "env_kwargs", "frames"}
        unknown = sorted(set(config) - known)
        if unknown:
            raise ValueError(f"checkpoint['config'] has unknown keys {unknown} (allowed: {sorted(known)}).")
        scenario = config.get("scenario", {})
        if dataclasses.is_dataclass(scenario):
            scenario = dataclasses.asdict(scenario)
        if not isinstance(scenario, Mapping):
            raise ValueError(f"checkpoint['config']['scenario'] must be a dict, got {type(scenario).__name__}.")
        mean_field = config.get("mean_field")
        env_kwargs = dict(config.get("env_kwargs") or {})
        if isinstance(mean_field, bool):  # the oldest form: a flag, the settings in env_kwargs
            if not mean_field:
                mean_field = None
            else:
                radius = env_kwargs.pop("radius", None)
                if radius == "d_nei":
                    radius = float(ScenarioConfig(**saved_scenario(scenario)).d_nei)
                kwargs = dict(env_kwargs.pop("mean_field_kwargs", {}) or {})
                kwargs.setdefault("normalize_count", True)  # the transform's default of the time
                mean_field = {"radius": radius, "weighting": env_kwargs.pop("weighting", "inverse_distance"), **kwargs}
        elif isinstance(mean_field, Mapping):
            mean_field = {"normalize_count": True, **mean_field}  # saved without it: the default of the time
        elif mean_field is not None:
            raise ValueError(
                f"checkpoint['config']['mean_field'] must be None, a bool or a dict, got {type(mean_field).__name__}."
            )
        if isinstance(mean_field, Mapping):
            allowed = {f.name for f in dataclasses.fields(MeanFieldSpec)}
            extra = sorted(set(mean_field) - allowed)
            if extra:
                raise ValueError(f"checkpoint['config']['mean_field'] has unknown keys {extra} (allowed: {sorted(allowed)}).")
        try:
            return cls(
                observation_dim=config["observation_dim"],
                num_cells=config["num_cells"],
                mode=config.get("mode", "ctfde"),
                mean_field=mean_field,
                scenario=scenario,
                n_observed_hazards=config.get("n_observed_hazards"),
                name=name or config.get("name", "policy"),
                action_center=config.get("action_center"),
                residual_scale=config.get("residual_scale", 0.75),
                shield_radius=config.get("shield_radius", 0.0),
                neighbours=config.get("neighbours", 0),
            )
        except (TypeError, ValueError) as err:
            raise ValueError(f"checkpoint['config']: {err}") from err

    # ------------------------------------------------------------------ what consumers build
    def mean_field_transform(self, **overrides):
        """The extended observation's transforms (:meth:`MeanFieldSpec.transform`), or ``None`` without a mean field."""
        return None if self.mean_field is None else self.mean_field.transform(**overrides)

    def neighbour_set_transform(self, **overrides) -> Optional[NeighbourSetTransform]:
        """The neighbour-set layout's transform on the policy's scenario, or ``None`` with ``neighbours=0``.

        ``overrides`` changes any :class:`~torchrl_ctfde.transforms.NeighbourSetTransform` argument
        (``scenario`` included: an env's own, as :func:`make_policy_env` passes).

        Examples:
            >>> t = PolicySpec(observation_dim=32, neighbours=3).neighbour_set_transform()
            >>> t.k, t.radius, PolicySpec(observation_dim=32).neighbour_set_transform()
            (3, 2.0, None)
        """
        if not self.neighbours:
            return None
        return NeighbourSetTransform(**{"k": self.neighbours, "scenario": self.scenario, **overrides})

    @property
    def layout(self) -> str:
        """The observation layout in words, as errors name it."""
        return _layout_words(self.neighbours > 0, self.observation_dim, self.neighbours)

    def make_actor(self):
        """An untrained actor of this shape.

        :func:`~torchrl_ctfde.modules.make_neighbour_set_actor` with ``neighbours``, else
        :func:`~torchrl_ctfde.modules.make_actor` (with its residual head and shield when asked).
        """
        if self.neighbours:
            return make_neighbour_set_actor(self.observation_dim, self.neighbours, num_cells=self.num_cells)
        return make_actor(self.observation_dim, num_cells=self.num_cells, action_center=self.action_center,
                          residual_scale=self.residual_scale, shield_radius=self.shield_radius)

    def load_actor(self, state_dict: Mapping[str, Any], *, source: str = "the actor file"):
        """:meth:`make_actor` with ``state_dict`` loaded (strictly), in eval mode.

        Args:
            state_dict: the actor's weights (an actor file's ``"actor"``).
            source: what holds them, for the error message.

        Raises:
            ValueError: weights of another observation layout (a neighbour-set actor's under a
                spec without ``neighbours``, or the other way round, or an observation of another
                width), naming both layouts; or weights that do not fit the actor otherwise.

        Examples:
            >>> spec = PolicySpec(observation_dim=32, num_cells=(8,), neighbours=4)
            >>> spec.load_actor(spec.make_actor().state_dict()).in_keys[1]
            ('agents', 'neighbour_set')
            >>> flat = PolicySpec(observation_dim=32, num_cells=(8,)).make_actor().state_dict()
            >>> import textwrap
            >>> try:
            ...     spec.load_actor(flat)
            ... except ValueError as err:
            ...     print(textwrap.fill(str(err), 96))
            the actor file holds the weights of an actor of the flat observation layout (32 features), but
            its config gives the neighbour-set observation layout (32 features, the 4 nearest UAVs within
            d_nei and the path share): an observation layout this actor file does not match.
        """
        found = _state_layout(state_dict)
        wanted = (self.neighbours > 0, self.observation_dim)
        if found is not None and found != wanted:
            raise ValueError(
                f"{source} holds the weights of an actor of the {_layout_words(*found, None)}, but its config gives "
                f"the {self.layout}: an observation layout this actor file does not match."
            )
        actor = self.make_actor()
        try:
            actor.load_state_dict(state_dict, strict=True)
        except RuntimeError as err:
            cells = list(self.num_cells)
            what = (f"make_neighbour_set_actor({self.observation_dim}, {self.neighbours}, num_cells={cells})"
                    if self.neighbours else
                    f"make_actor({self.observation_dim}, num_cells={cells}, action_center={self.action_center})")
            raise ValueError(f"{source}'s actor does not fit {what} ({self.layout}): {err}") from err
        return actor.eval()


def _layout_words(neighbour_set: bool, width: int, k: Optional[int]) -> str:
    if not neighbour_set:
        return f"flat observation layout ({width} features)"
    nearest = "nearest UAVs" if k is None else f"{k} nearest UAVs"
    return f"neighbour-set observation layout ({width} features, the {nearest} within d_nei and the path share)"


def _state_layout(state_dict: Mapping[str, Any]) -> Optional[Tuple[bool, int]]:
    """``(neighbour_set, observation width)`` of an actor's weights, or ``None`` when they are of neither actor.

    A :class:`~torchrl_ctfde.modules.NeighbourSetNet` has a per-neighbour encoder ``phi``; its head
    ``rho`` reads the observation, the mean and max codes and two scalars (count, path share).
    The number of slots is not in the weights (it only scales the count).
    """
    def weights(prefix):
        return [v for name, v in state_dict.items()
                if name.startswith(prefix) and name.endswith(".weight") and isinstance(v, torch.Tensor) and v.dim() == 2]

    phi, rho = weights("module.0.module.phi."), weights("module.0.module.rho.")
    if phi and rho:
        return True, int(rho[0].shape[1]) - 2 * int(phi[-1].shape[0]) - 2
    flat = weights("module.0.module.0.")
    return (False, int(flat[0].shape[1])) if flat else None


def make_policy_env(spec: PolicySpec, *, scenario_overrides: Optional[Mapping[str, Any]] = None, **env_kwargs):
    """The env a policy of ``spec`` flies: its mode, scenario, hazard slots and mean field.

    It is :func:`~torchrl_ctfde.envs.make_uav_env` of the spec's mode, :class:`MeanFieldSpec` and
    ``neighbours`` (the :class:`~torchrl_ctfde.transforms.NeighbourSetTransform` after the mean
    field, on the env's own scenario).

    Args:
        spec: the policy's :class:`PolicySpec`.
        scenario_overrides: scenario fields that the instance sets on top of the policy's (e.g. a
            table's hazard radius); the :data:`POLICY_SCENARIO_FIELDS` stay the policy's.
        **env_kwargs: :class:`~torchrl_ctfde.envs.UAVPathfindingEnv` arguments (``num_envs``,
            ``n_uavs``, ``seed``, ``change_interval``, ``max_steps``...). A ``scenario`` given here
            is the instance's scene; the policy's :data:`POLICY_SCENARIO_FIELDS` (tangent frame,
            observation layout, IFDS margin) replace its own.

    Returns:
        a :class:`~torchrl.envs.TransformedEnv` (with the mean-field and neighbour-set transforms
        when the spec has them).

    Raises:
        ValueError: ``mode`` or ``n_observed_hazards`` given that disagree with the spec.
    """
    for key in ("mode", "n_observed_hazards"):
        if key in env_kwargs and env_kwargs[key] != getattr(spec, key):
            raise ValueError(f"make_policy_env: {key}={env_kwargs[key]!r} disagrees with the policy's {getattr(spec, key)!r}.")
        env_kwargs.pop(key, None)
    scenario = env_kwargs.pop("scenario", None)
    if scenario is None:
        scenario = spec.scenario
    else:
        scenario = dataclasses.replace(scenario, **{k: getattr(spec.scenario, k) for k in POLICY_SCENARIO_FIELDS})
    if scenario_overrides:
        scenario = dataclasses.replace(scenario, **scenario_overrides)
    env = make_uav_env(spec.mode, spec.mean_field, scenario=scenario, n_observed_hazards=spec.n_observed_hazards,
                       neighbours=spec.neighbours, **env_kwargs)
    width = env.observation_spec["agents", "observation"].shape[-1]
    if width != spec.observation_dim:
        raise ValueError(f"make_policy_env: the env's observation is {width} wide, the policy reads {spec.observation_dim}.")
    return env


_HOW_TO = (
    "an actor file holds {'actor': state_dict, 'config': PolicySpec.to_config()} (what training writes); "
    "torchrl_ctfde.policy_spec.convert_actor_file(path) rewrites an older one that PolicySpec.from_config can read"
)


def read_actor_file(path) -> tuple:
    """The ``(state_dict, PolicySpec)`` of an actor file, today's form or an older one.

    Raises:
        FileNotFoundError: no such file. ValueError: not an actor file, or an inconsistent config
        (the field named, and what an actor file holds).
    """
    if not os.path.isfile(path):
        raise FileNotFoundError(f"no actor file at {os.fspath(path)!r}.")
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    if not isinstance(ckpt, Mapping):
        raise ValueError(f"{os.fspath(path)} holds a {type(ckpt).__name__}: {_HOW_TO}.")
    state = next((ckpt[k] for k in ("actor", "actor_state_dict", "state_dict") if k in ckpt), None)
    config = ckpt.get("config")
    if state is None or not isinstance(config, Mapping):
        raise ValueError(f"{os.fspath(path)} has keys {sorted(ckpt)}: {_HOW_TO}.")
    try:
        spec = PolicySpec.from_config(config, name=config.get("name"))
    except ValueError as err:
        raise ValueError(f"{os.fspath(path)}: {err} ({_HOW_TO}).") from err
    return state, spec


def convert_actor_file(path, out=None):
    """Rewrites an actor file in today's form (``config`` = :meth:`PolicySpec.to_config`); returns the path written.

    Examples:
        >>> import os, tempfile, torch
        >>> from torchrl_ctfde.modules.actor_critic import make_actor
        >>> old = os.path.join(tempfile.mkdtemp(), "old.pt")  # the oldest form: a flag and env_kwargs
        >>> torch.save({"actor": make_actor(65, num_cells=[8]).state_dict(), "config": {"observation_dim": 65,
        ...             "num_cells": [8], "mode": "ctfde", "mean_field": True, "env_kwargs": {"radius": "d_nei"}}}, old)
        >>> new = convert_actor_file(old, old.replace("old", "new"))
        >>> torch.load(new, weights_only=False)["config"]["mean_field"]["radius"]
        2.0
    """
    state, spec = read_actor_file(path)
    out = path if out is None else out
    torch.save({"actor": state, "config": spec.to_config()}, out)
    return out
