"""The neighbour-set observation: each agent's nearest neighbours as a padded set, and its path-length share."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase, unravel_key
from tensordict.utils import NestedKey
from torchrl.data.tensor_specs import Composite, TensorSpec, Unbounded
from torchrl.envs.transforms import Transform, TransformedEnv
from torchrl.envs.transforms.utils import _set_missing_tolerance

from torchrl_ctfde.envs.scenario import ScenarioConfig
from torchrl_ctfde.validation import check_int, require

__all__ = ["NeighbourSetTransform", "neighbour_set"]

_DEFAULT_IN_KEYS = (("agents", "position"), ("agents", "velocity"), ("agents", "info", "path_length"))
_DEFAULT_OUT_KEYS = (("agents", "neighbour_set"), ("agents", "path_share"))
_DEFAULT_OBS_KEY = ("agents", "observation")
_NAME = "NeighbourSetTransform"


def _require(cond: bool, key: str, allowed: str, value) -> None:
    require(cond, f"{_NAME}: {key}", allowed, value)


def _positive(key: str, value) -> float:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) and value > 0
    _require(ok, key, "a positive finite number", value)
    return float(value)


def _missing(key: NestedKey, keys) -> KeyError:
    return KeyError(f"{_NAME}: {key!r} not found (keys: {sorted(map(str, keys))}).")


def neighbour_set(position: torch.Tensor, velocity: torch.Tensor, *, k: int, radius: float, v0: float) -> torch.Tensor:
    """The padded neighbour set of every agent, as :class:`NeighbourSetTransform` writes it.

    The pure function behind :meth:`NeighbourSetTransform.neighbour_set`, for code that holds
    tensors rather than tensordicts (a deployment runtime). No branch depends on the number of
    agents ``n`` (``k`` never-present candidates follow the agents, so the ``k`` slots fill the
    same way whether ``n - 1 < k`` or not), so it traces with a dynamic ``n`` (``torch.export``).

    Args:
        position (torch.Tensor): ``[*batch, n, d]`` with ``d`` in ``{2, 3}``.
        velocity (torch.Tensor): same shape.

    Keyword Args:
        k (int): number of slots.
        radius (float): neighbourhood radius (and relative-position scale).
        v0 (float): relative-velocity scale.

    Returns:
        ``[*batch, n, k, 2 d + 1]``: nearest first, empty slots zero. Differentiable in the
        positions and velocities (the neighbour choice itself is not).

    Examples:
        >>> import torch
        >>> p = torch.tensor([[0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [0.0, 1.5, 1.0]])
        >>> neighbour_set(p, torch.zeros_like(p), k=3, radius=1.6, v0=1.0)[0, :, -1]  # UAV 0 sees 1 and 2
        tensor([1., 1., 0.])
    """
    dtype = position.dtype if position.dtype.is_floating_point else torch.get_default_dtype()
    position, velocity = position.to(dtype), velocity.to(dtype)
    n, d = position.shape[-2:]
    batch = position.shape[:-2]
    # the choice runs in at least float32 on detached positions; the difference-based cdist
    # gives exact zeros for coincident agents
    pos = position.detach().to(torch.promote_types(dtype, torch.float32))
    dist = torch.cdist(pos, pos, compute_mode="donot_use_mm_for_euclid_dist")
    others = ~torch.eye(n, dtype=torch.bool, device=dist.device)
    keep = others & (dist < radius)  # NaN distances are never neighbours
    dist = torch.where(keep, dist, torch.full_like(dist, math.inf))
    # after the n agents, k candidates that are never present: the stable sort puts them last
    keep = torch.cat([keep, keep.new_zeros(*batch, n, k)], dim=-1)
    dist = torch.cat([dist, dist.new_full((*batch, n, k), math.inf)], dim=-1)
    order = dist.argsort(dim=-1, stable=True)[..., :k]  # [*batch, n, k]
    present = keep.gather(-1, order).unsqueeze(-1)
    index = order.clamp(max=n - 1).unsqueeze(-1).expand(*batch, n, k, d)  # a padded candidate reads any agent

    def relative(x):
        # row i, slot s: x of the s-th nearest neighbour of i, minus x^i
        return x.unsqueeze(-3).expand(*batch, n, n, d).gather(-2, index) - x.unsqueeze(-2)

    features = torch.cat(
        [relative(position) / radius, relative(velocity) / v0, torch.ones_like(present, dtype=dtype)],
        dim=-1,
    )
    return torch.where(present, features, torch.zeros((), dtype=dtype, device=features.device))


class NeighbourSetTransform(Transform):
    r"""Writes each agent's ``k`` nearest neighbours as a padded set, and its path-length share.

    For agent :math:`i` at :math:`p^i` with velocity :math:`v^i`, the neighbours are the *other*
    agents :math:`j` strictly closer than ``radius`` (:math:`\lVert p^j - p^i \rVert < r`, the
    scenario's ``d_nei`` by default: the agents its own IFDS step avoids). The ``k`` nearest of them,
    nearest first (equal distances: lower agent index first), fill the slots of
    ``("agents", "neighbour_set")`` ``[*batch, n, k, 2 d + 1]`` (``7`` features for 3-D positions):

    .. math::

        \left(\frac{p^j - p^i}{r},\ \frac{v^j - v^i}{v_0},\ 1\right),

    the last feature being the presence flag. Slots beyond the number of neighbours (fewer than
    ``k`` within the radius, a team of ``n <= k`` agents, a single agent) are all zeros, flag
    included, so a set encoder can mask them. Coincident agents are neighbours at distance ``0``
    (relative position ``0``): every feature stays finite.

    ``("agents", "path_share")`` ``[*batch, n, 1]`` is the path flown so far over the total-length
    bound of the path constraint (eq. 5), ``path_length / max_path_length`` with
    ``max_path_length = Le_total`` of the scenario by default: ``1`` is where the constraint starts
    to be violated (the share keeps growing beyond it).

    The transform reads the positions, velocities and path lengths (its ``in_keys``) and writes its
    two ``out_keys`` at reset and at every step; with ``concat=True`` it also appends the flattened
    set and the share to ``observation_key`` (``D + k (2 d + 1) + 1`` features), for an actor that
    reads one flat vector. All agents are processed at once (one pairwise distance matrix and a
    stable ``argsort`` over it), over any leading batch dimensions; the transform is stateless and
    has no inverse.

    ``radius``, ``v0`` and ``max_path_length`` left to ``None`` come from ``scenario`` (a
    :class:`~torchrl_ctfde.envs.ScenarioConfig`, its defaults if not given): ``d_nei``, ``v0`` and
    ``le_total``. Inside a :class:`~torchrl.envs.TransformedEnv` whose base env carries its own
    ``scenario`` (a :class:`~torchrl_ctfde.envs.UAVPathfindingEnv`; a batched env of them is not
    looked into), a value taken from the default scenario that differs from the env's is refused
    (pass ``scenario=env.scenario``), so the scales cannot silently disagree with the env.

    Args:
        in_keys (sequence of NestedKey, optional): the per-agent positions ``[*batch, n, 2 | 3]``,
            velocities (same shape) and path lengths ``[*batch, n, 1]``, in that order. Defaults to
            ``[("agents", "position"), ("agents", "velocity"), ("agents", "info", "path_length")]``.
        out_keys (sequence of NestedKey, optional): where the set and the share are written.
            Defaults to ``[("agents", "neighbour_set"), ("agents", "path_share")]``.

    Keyword Args:
        k (int, optional): number of neighbour slots, ``>= 1``. Defaults to ``4``.
        radius (float, optional): neighbourhood radius ``r`` (and relative-position scale).
            Defaults to ``scenario.d_nei``.
        v0 (float, optional): relative-velocity scale. Defaults to ``scenario.v0``.
        max_path_length (float, optional): the path-length bound the share divides by. Defaults to
            ``scenario.le_total``.
        scenario (ScenarioConfig, optional): where the defaults above come from. Defaults to
            ``ScenarioConfig()``.
        concat (bool, optional): also append the flattened set and the share to
            ``observation_key``. Defaults to ``False``.
        observation_key (NestedKey, optional): the observation ``[*batch, n, D]`` that
            ``concat=True`` extends. Defaults to ``("agents", "observation")``.

    Raises:
        ValueError: a bad parameter (``k < 1``, a non-positive ``radius``, ``v0`` or
            ``max_path_length``, keys that are not three in-keys and two distinct out-keys...),
            positions that are not 2-D or 3-D, inputs whose shapes disagree, or (in an env) a
            default taken from a scenario other than the env's.
        TypeError: ``k`` not an integer, ``scenario`` not a ``ScenarioConfig``, a non-Composite
            observation spec.
        KeyError: an in-key (or, with ``concat``, the observation) missing from the data or spec.

    Examples:
        >>> import torch
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl_ctfde.envs import UAVPathfindingEnv
        >>> from torchrl_ctfde.transforms import NeighbourSetTransform
        >>> base = UAVPathfindingEnv(num_envs=4, n_uavs=6, mode="ctfde", seed=0)
        >>> env = TransformedEnv(base, NeighbourSetTransform(k=3, scenario=base.scenario))
        >>> td = env.rollout(3)
        >>> td["next", "agents", "neighbour_set"].shape, td["next", "agents", "path_share"].shape
        (torch.Size([4, 3, 6, 3, 7]), torch.Size([4, 3, 6, 1]))

        With ``concat=True`` a plain MLP reads everything from the observation:

        >>> flat = TransformedEnv(base, NeighbourSetTransform(k=3, scenario=base.scenario, concat=True))
        >>> flat.observation_spec["agents", "observation"].shape  # 32 + 3 * 7 + 1
        torch.Size([4, 6, 54])

        Offline, e.g. on data sampled from a replay buffer: UAV 0 sees UAV 1 (nearest) then UAV 2;
        UAVs 1 and 2 are 1.8 m apart, outside the radius, so each sees UAV 0 only:

        >>> from tensordict import TensorDict
        >>> t = NeighbourSetTransform(k=2, radius=1.6, v0=1.0, max_path_length=30.0)
        >>> data = TensorDict({"agents": {
        ...     "position": torch.tensor([[[0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [0.0, 1.5, 1.0]]]),
        ...     "velocity": torch.tensor([[[1.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]]),
        ...     "info": {"path_length": torch.tensor([[[3.0], [0.0], [15.0]]])},
        ... }}, batch_size=[1])
        >>> out = t(data)
        >>> out["agents", "neighbour_set"][0, 0]
        tensor([[ 0.6250,  0.0000,  0.0000, -1.0000,  0.0000,  0.0000,  1.0000],
                [ 0.0000,  0.9375,  0.0000, -1.0000,  0.0000,  0.0000,  1.0000]])
        >>> out["agents", "neighbour_set"][0, 1, :, -1], out["agents", "path_share"][0, :, 0]
        (tensor([1., 0.]), tensor([0.1000, 0.0000, 0.5000]))
    """

    invertible = False

    def __init__(
        self,
        in_keys: Sequence[NestedKey] | None = None,
        out_keys: Sequence[NestedKey] | None = None,
        *,
        k: int = 4,
        radius: float | None = None,
        v0: float | None = None,
        max_path_length: float | None = None,
        scenario: ScenarioConfig | None = None,
        concat: bool = False,
        observation_key: NestedKey = _DEFAULT_OBS_KEY,
    ):
        k = check_int(f"{_NAME}: k", k, minimum=1)
        if scenario is not None and not isinstance(scenario, ScenarioConfig):
            raise TypeError(f"{_NAME}: scenario must be a ScenarioConfig, got {type(scenario).__name__}.")
        source = scenario if scenario is not None else ScenarioConfig()
        # the values taken from the default scenario, checked against an env's own scenario
        self._defaulted = {} if scenario is not None else {
            name: attr for name, attr, value in (
                ("radius", "d_nei", radius), ("v0", "v0", v0), ("max_path_length", "le_total", max_path_length)
            ) if value is None
        }
        radius = _positive("radius", source.d_nei if radius is None else radius)
        v0 = _positive("v0", source.v0 if v0 is None else v0)
        max_path_length = _positive("max_path_length", source.le_total if max_path_length is None else max_path_length)

        super().__init__()
        self._set_keys("in_keys", _DEFAULT_IN_KEYS if in_keys is None else in_keys, 3,
                       "three keys: positions, velocities, path lengths")
        self._set_keys("out_keys", _DEFAULT_OUT_KEYS if out_keys is None else out_keys, 2,
                       "two keys: the neighbour set, the path share")
        try:
            observation_key = unravel_key(observation_key)
        except Exception as err:
            raise ValueError(f"{_NAME}: observation_key must be a nested key, got {observation_key!r}.") from err
        written = set(self.out_keys)
        if len(written) != 2 or written & {*self.in_keys, observation_key}:
            raise ValueError(
                f"{_NAME}: out_keys {self.out_keys} must differ from each other, from the in_keys {self.in_keys} "
                f"and from the observation key {observation_key!r}."
            )
        if concat and observation_key in self.in_keys:
            raise ValueError(f"{_NAME}: observation_key {observation_key!r} must not be an in_key.")
        self.k = k
        self.radius = radius
        self.v0 = v0
        self.max_path_length = max_path_length
        self.concat = bool(concat)
        self.observation_key = observation_key

    def _set_keys(self, name: str, keys, count: int, allowed: str) -> None:
        if isinstance(keys, tuple) and not all(isinstance(part, str) for part in keys):
            keys = list(keys)  # a tuple of keys, not one nested key
        try:
            setattr(self, name, keys)
        except Exception as err:
            raise ValueError(f"{_NAME}: {name} must be {allowed} (nested keys), got {keys!r}.") from err
        _require(len(getattr(self, name)) == count, name, allowed, keys)

    # ------------------------------------------------------------------ maths
    def neighbour_set(self, position: torch.Tensor, velocity: torch.Tensor) -> torch.Tensor:
        """The padded neighbour set of every agent.

        Args:
            position (torch.Tensor): ``[*batch, n, d]`` with ``d`` in ``{2, 3}``.
            velocity (torch.Tensor): same shape.

        Returns:
            ``[*batch, n, k, 2 d + 1]``: nearest first, empty slots zero. Differentiable in the
            positions and velocities (the neighbour choice itself is not).
        """
        return neighbour_set(position, velocity, k=self.k, radius=self.radius, v0=self.v0)

    def path_share(self, path_length: torch.Tensor) -> torch.Tensor:
        """``path_length / max_path_length``, in the path length's (floating) dtype."""
        dtype = path_length.dtype if path_length.dtype.is_floating_point else torch.get_default_dtype()
        return path_length.to(dtype) / self.max_path_length

    # ------------------------------------------------------------ tensordicts
    def _check(self, pos_shape, vel_shape, len_shape, obs_shape=None, env_batch_dims: int = 0) -> None:
        pos_key, vel_key, len_key = self.in_keys
        if len(pos_shape) < 2 or pos_shape[-1] not in (2, 3) or len(pos_shape) - 2 < env_batch_dims:
            raise ValueError(
                f"{_NAME}: {pos_key!r} must hold 2-D or 3-D positions [*batch, n_agents, 2 | 3], got shape "
                f"{tuple(pos_shape)}."
            )
        if tuple(vel_shape) != tuple(pos_shape):
            raise ValueError(
                f"{_NAME}: velocities {vel_key!r} of shape {tuple(vel_shape)} do not match the positions "
                f"{pos_key!r} of shape {tuple(pos_shape)}."
            )
        if tuple(len_shape) != (*pos_shape[:-1], 1):
            raise ValueError(
                f"{_NAME}: path lengths {len_key!r} must be [*batch, n_agents, 1] = {(*pos_shape[:-1], 1)}, got "
                f"shape {tuple(len_shape)}."
            )
        if obs_shape is not None and tuple(obs_shape[:-1]) != tuple(pos_shape[:-1]):
            raise ValueError(
                f"{_NAME}: concat=True needs an observation {self.observation_key!r} of shape "
                f"[*batch, n_agents, D] = {(*pos_shape[:-1], 'D')}, got {tuple(obs_shape)}."
            )

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        keys = list(self.in_keys) + ([self.observation_key] if self.concat else [])
        values = [next_tensordict.get(key, None) for key in keys]
        missing = [key for key, value in zip(keys, values) if value is None]
        if missing:
            if self.missing_tolerance:
                return next_tensordict
            raise _missing(missing[0], next_tensordict.keys(True, True))
        position, velocity, path_length = values[:3]
        observation = values[3] if self.concat else None
        self._check(position.shape, velocity.shape, path_length.shape,
                    None if observation is None else observation.shape)
        neighbours = self.neighbour_set(position, velocity)
        share = self.path_share(path_length)
        set_key, share_key = self.out_keys
        next_tensordict.set(set_key, neighbours)
        next_tensordict.set(share_key, share)
        if observation is not None:
            dtype = observation.dtype if observation.dtype.is_floating_point else torch.get_default_dtype()
            flat = torch.cat([observation.to(dtype), neighbours.flatten(-2).to(dtype), share.to(dtype)], dim=-1)
            next_tensordict.set(self.observation_key, flat)
        return next_tensordict

    forward = _call

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        with _set_missing_tolerance(self, True):
            tensordict_reset = self._call(tensordict_reset)
        return tensordict_reset

    # ------------------------------------------------------------------ specs
    def _check_parent_scenario(self) -> None:
        if not self._defaulted:
            return
        env = self.parent
        while isinstance(env, TransformedEnv):
            env = env.base_env
        # instance attributes only: a batched env's __getattr__ would reach into its workers
        scenario = None if env is None else vars(env).get("scenario")
        if not isinstance(scenario, ScenarioConfig):
            return
        for name, attr in self._defaulted.items():
            if getattr(scenario, attr) != getattr(self, name):
                raise ValueError(
                    f"{_NAME}: {name}={getattr(self, name)!r} comes from the default ScenarioConfig "
                    f"({attr}), but the env's scenario has {attr}={getattr(scenario, attr)!r}; pass "
                    f"scenario=env.scenario (or {name}= explicitly)."
                )

    def transform_observation_spec(self, observation_spec: TensorSpec) -> TensorSpec:
        if not isinstance(observation_spec, Composite):
            raise TypeError(
                f"{_NAME} needs a Composite observation spec holding {self.in_keys}, got "
                f"{type(observation_spec).__name__}."
            )
        self._check_parent_scenario()
        keys = set(observation_spec.keys(True, True))
        needed = list(self.in_keys) + ([self.observation_key] if self.concat else [])
        for key in needed:
            if key not in keys:
                raise _missing(key, keys)
        pos_spec, vel_spec, len_spec = (observation_spec[key] for key in self.in_keys)
        obs_spec = observation_spec[self.observation_key] if self.concat else None
        self._check(pos_spec.shape, vel_spec.shape, len_spec.shape,
                    None if obs_spec is None else obs_spec.shape, env_batch_dims=len(observation_spec.shape))
        dtype = pos_spec.dtype if pos_spec.dtype.is_floating_point else torch.get_default_dtype()
        features = 2 * pos_spec.shape[-1] + 1
        set_key, share_key = self.out_keys
        # relative velocities and path lengths have no bound in general (point-mass dynamics)
        observation_spec[set_key] = Unbounded(
            shape=(*pos_spec.shape[:-1], self.k, features), dtype=dtype, device=pos_spec.device
        )
        len_dtype = len_spec.dtype if len_spec.dtype.is_floating_point else torch.get_default_dtype()
        observation_spec[share_key] = Unbounded(shape=len_spec.shape, dtype=len_dtype, device=len_spec.device)
        if obs_spec is not None:
            obs_dtype = obs_spec.dtype if obs_spec.dtype.is_floating_point else torch.get_default_dtype()
            observation_spec[self.observation_key] = Unbounded(
                shape=(*obs_spec.shape[:-1], obs_spec.shape[-1] + self.k * features + 1),
                dtype=obs_dtype,
                device=obs_spec.device,
            )
        return observation_spec

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(in_keys={self.in_keys}, out_keys={self.out_keys}, k={self.k}, "
            f"radius={self.radius}, v0={self.v0}, max_path_length={self.max_path_length}, concat={self.concat})"
        )
