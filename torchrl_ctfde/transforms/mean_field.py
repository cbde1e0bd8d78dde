"""Distance-weighted mean-field observation (CTFDE extended observation, eq. (7.1))."""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase, unravel_key
from tensordict.utils import NestedKey
from torchrl.data.tensor_specs import Composite, TensorSpec, Unbounded
from torchrl.envs.transforms import Transform
from torchrl.envs.transforms.utils import _set_missing_tolerance

from torchrl_ctfde.validation import WEIGHTINGS, check_choice, require

__all__ = ["MeanFieldTransform"]

_DEFAULT_OBS_KEY = ("agents", "observation")
_DEFAULT_POS_KEY = ("agents", "position")
_DEFAULT_OUT_KEY = ("agents", "mean_field_observation")


def _missing(key: NestedKey, keys) -> KeyError:
    return KeyError(f"MeanFieldTransform: {key!r} not found (keys: {sorted(map(str, keys))}).")


def _require(cond: bool, key: str, allowed: str, value) -> None:
    """:func:`~torchrl_ctfde.validation.require` with the message prefixed by the class name."""
    require(cond, f"MeanFieldTransform: {key}", allowed, value)


class MeanFieldTransform(Transform):
    r"""Writes the distance-weighted mean field of the other agents' observations.

    For every agent :math:`i` this is eq. (7.1) of the CTFDE paper:

    .. math::

        \tilde z^i = \frac{1}{W_i} \sum_{j \in \mathcal{N}^i} w_{ij} z^j, \qquad
        W_i = \sum_{j \in \mathcal{N}^i} w_{ij}, \qquad
        w_{ij} = \frac{1}{\max(\lVert p^i - p^j \rVert, \epsilon)},

    where :math:`\mathcal{N}^i` are the *other* agents (self excluded) strictly
    closer than ``radius`` to agent :math:`i` (all other agents if ``radius`` is
    ``None``). With ``weighting="uniform"`` every neighbour has :math:`w_{ij}=1`:
    the plain mean field of Yang et al. (2018), for ablations.

    The result has the observation's shape with **one extra feature** along
    the last dimension: ``out[..., :-1]`` is :math:`\tilde z^i` and
    ``out[..., -1]`` the neighbour count :math:`|\mathcal{N}^i|` (scaled as
    ``normalize_count`` says; ``count_feature=False`` drops it and gives the
    paper's :math:`z^i_{ext} = (z^i, \tilde z^i)` exactly). An agent without
    neighbours gets :math:`\tilde z^i = 0` and a count of 0, so a policy can
    tell "nobody around" from "neighbours whose mean observation is zero".
    Distances are floored at ``eps`` (never below the square root of the
    dtype's smallest normal number), so coincident agents get a finite weight.

    Only the out-keys are written: observations and positions are read, never
    changed. The CTFDE extended observation
    :math:`(z^i, \tilde z^i, |\mathcal{N}^i|)` is an in-key concatenated with
    its out-key: compose with :class:`~torchrl.envs.transforms.CatTensors`
    (``sort=False`` keeps :math:`z^i` first, ``del_keys=False``), as below and
    in :meth:`~torchrl_ctfde.policy_spec.MeanFieldSpec.transform`. All agents
    are processed at once (``torch.cdist`` in its difference-based mode, exact
    for coincident agents, then a batched matrix product), over any leading
    batch dimensions; the transform is stateless.

    Args:
        in_keys (NestedKey or sequence of NestedKey, optional): the per-agent
            observation(s) :math:`z` to average, of shape
            ``[*batch, n_agents, *features]`` (agent dimension at ``agent_dim``).
            Defaults to ``[("agents", "observation")]``.
        out_keys (NestedKey or sequence of NestedKey, optional): where each mean
            field is written, one per in_key. Defaults to
            ``[("agents", "mean_field_observation")]`` (with several in_keys the
            default is ``"<in_key leaf>_mean_field"`` next to each in_key).

    Keyword Args:
        position_key (NestedKey, optional): per-agent positions of shape
            ``[*batch, n_agents, 2 | 3]``. Defaults to ``("agents", "position")``
            unless ``position_dims`` is given.
        position_dims (tuple of int, optional): ``(start, stop)``: read the
            positions from ``obs[..., start:stop]`` of the first in_key instead of
            a separate key, for envs that embed them in the observation (VMAS:
            ``(0, 2)``). Requires ``agent_dim=-2`` and ``stop - start`` in
            ``{2, 3}``. Exclusive with ``position_key``.
        weighting (str, optional): ``"inverse_distance"`` (the paper, default) or
            ``"uniform"``.
        radius (float, optional): neighbourhood radius; agents at distance
            ``>= radius`` are not neighbours. ``None`` (default): every other
            agent is a neighbour.
        eps (float, optional): distance floor of the inverse-distance weights.
            Defaults to ``1e-3``.
        agent_dim (int, optional): the (negative) agent dimension of the
            observations. Defaults to ``-2``. Positions always have their agent
            dimension at ``-2``.
        count_feature (bool, optional): append the neighbour count. Defaults to
            ``True``.
        normalize_count (bool or float, optional): ``True`` divides the count
            by ``n_agents - 1`` (the fraction of teammates around, which depends
            on the team size); a positive number divides it by that fixed number
            (``4.0`` in this library's envs: four neighbours read 1.0 in any
            team); ``False`` keeps the raw count. Defaults to ``True``.

    Raises:
        ValueError: bad parameters (unknown weighting, non-positive radius or
            eps, positive agent_dim, both position sources, an out_key that is
            an in_key or the position key...), a position whose
            last dimension is not 2 or 3, or an observation without an agent
            dimension.
        KeyError: an in_key or the position key is missing from the data or
            from the observation spec.

    Examples:
        >>> import torch
        >>> from torchrl.envs import CatTensors, Compose, TransformedEnv
        >>> from torchrl_ctfde.envs import UAVPathfindingEnv
        >>> from torchrl_ctfde.transforms import MeanFieldTransform
        >>> obs, mf = ("agents", "observation"), ("agents", "mean_field_observation")
        >>> base = UAVPathfindingEnv(num_envs=4, n_uavs=6, n_targets=4, mode="ctfde", seed=0)
        >>> td = TransformedEnv(base, MeanFieldTransform(radius=5.0)).rollout(3)
        >>> td["next", *mf].shape, td["next", *obs].shape  # z~ and the count; z untouched
        (torch.Size([4, 3, 6, 33]), torch.Size([4, 3, 6, 32]))

        The extended observation ``(z, z~, count)`` in place of the observation:

        >>> extended = Compose(
        ...     MeanFieldTransform(radius=5.0),
        ...     CatTensors([obs, mf], out_key=obs, sort=False, del_keys=False),
        ... )
        >>> TransformedEnv(base, extended).observation_spec[obs].shape
        torch.Size([4, 6, 65])

        VMAS keeps the agent positions in the first two observation features:

        >>> from torchrl.envs.libs.vmas import VmasEnv
        >>> env = TransformedEnv(
        ...     VmasEnv("navigation", num_envs=8, n_agents=4),
        ...     MeanFieldTransform(position_dims=(0, 2), weighting="uniform"),
        ... )
        >>> td = env.reset()
        >>> td["agents", "mean_field_observation"].shape
        torch.Size([8, 4, 19])

        Offline, e.g. on data sampled from a replay buffer (an agent with no
        neighbour within the radius gets zeros and a count of 0):

        >>> from tensordict import TensorDict
        >>> t = MeanFieldTransform(radius=1.5)
        >>> data = TensorDict(
        ...     {"agents": {
        ...         "observation": torch.tensor([[[1.0], [3.0], [5.0]]]),
        ...         "position": torch.tensor([[[0.0, 0.0], [1.0, 0.0], [9.0, 0.0]]]),
        ...     }},
        ...     batch_size=[1],
        ... )
        >>> t(data)["agents", "mean_field_observation"]
        tensor([[[3.0000, 0.5000],
                 [1.0000, 0.5000],
                 [0.0000, 0.0000]]])
    """

    invertible = False

    def __init__(
        self,
        in_keys: NestedKey | Sequence[NestedKey] | None = None,
        out_keys: NestedKey | Sequence[NestedKey] | None = None,
        *,
        position_key: NestedKey | None = None,
        position_dims: tuple[int, int] | None = None,
        weighting: str = "inverse_distance",
        radius: float | None = None,
        eps: float = 1e-3,
        agent_dim: int = -2,
        count_feature: bool = True,
        normalize_count: bool | float = True,
    ):
        super().__init__()
        self._set_keys("in_keys", _DEFAULT_OBS_KEY if in_keys is None else in_keys)
        in_keys = self.in_keys
        if out_keys is None and len(in_keys) > 1:
            out_keys = [
                (*key[:-1], f"{key[-1]}_mean_field") if isinstance(key, tuple) else f"{key}_mean_field"
                for key in in_keys
            ]
        self._set_keys("out_keys", _DEFAULT_OUT_KEY if out_keys is None else out_keys)
        out_keys = self.out_keys
        _require(len(out_keys) == len(in_keys), "out_keys", f"one key per in_key ({in_keys})", out_keys)

        check_choice("MeanFieldTransform: weighting", weighting, WEIGHTINGS)
        if radius is not None:
            radius = float(radius)
            _require(radius > 0, "radius", "a positive number or None", radius)
        eps = float(eps)
        _require(eps > 0 and math.isfinite(eps), "eps", "a positive finite number", eps)
        _require(isinstance(agent_dim, int) and agent_dim < 0, "agent_dim",
                 "a negative int (counted from the last dimension, so leading batch dimensions are free)", agent_dim)
        if not isinstance(normalize_count, bool):
            ok = isinstance(normalize_count, numbers.Real) and math.isfinite(normalize_count) and normalize_count > 0
            _require(ok, "normalize_count", "a bool or a positive finite number", normalize_count)
            normalize_count = float(normalize_count)

        if position_dims is not None:
            if position_key is not None:
                raise ValueError(
                    "MeanFieldTransform: give either position_key or position_dims, not both."
                )
            try:
                start, stop = (int(d) for d in position_dims)
            except Exception as err:
                raise ValueError(
                    f"MeanFieldTransform: position_dims must be a (start, stop) pair, got {position_dims!r}."
                ) from err
            _require(start >= 0 and stop - start in (2, 3), "position_dims",
                     "a non-negative (start, stop) slice of 2 or 3 features (2-D or 3-D positions)", position_dims)
            _require(agent_dim == -2, "agent_dim",
                     "-2 with position_dims (observations [*batch, n_agents, features])", agent_dim)
            position_dims = (start, stop)
        else:
            position_key = unravel_key(_DEFAULT_POS_KEY if position_key is None else position_key)

        written = set(out_keys)
        if len(written) != len(out_keys) or written & {*in_keys, position_key}:
            raise ValueError(
                f"MeanFieldTransform: out_keys {out_keys} must differ from each other, from the "
                f"in_keys {in_keys} and from the position key {position_key!r} (only out_keys are written)."
            )
        self.position_key = position_key
        self.position_dims = position_dims
        self.weighting = weighting
        self.radius = radius
        self.eps = eps
        self.agent_dim = agent_dim
        self.count_feature = bool(count_feature)
        self.normalize_count = normalize_count

    def _set_keys(self, name: str, keys) -> None:
        """Sets ``in_keys`` / ``out_keys`` through :class:`~torchrl.envs.transforms.Transform`'s setter
        (a key or a sequence of keys, unravelled), with a message naming ``name`` if they are not keys."""
        try:
            setattr(self, name, keys)
        except Exception as err:
            raise ValueError(
                f"MeanFieldTransform: {name} must be a nested key or a sequence of nested keys, got {keys!r}."
            ) from err
        _require(len(getattr(self, name)) > 0, name, "a non-empty key list", keys)

    # ------------------------------------------------------------------ maths
    def mean_field(self, observation: torch.Tensor, position: torch.Tensor) -> torch.Tensor:
        """Computes the mean field (plus the count feature) of one observation tensor.

        Args:
            observation (torch.Tensor): ``[*batch, n_agents, *features]`` with the
                agent dimension at ``agent_dim``.
            position (torch.Tensor): ``[*batch, n_agents, 2 | 3]``.

        Returns:
            a tensor shaped like ``observation`` with ``count_feature`` extra
            features along the last dimension.
        """
        agent_dim = self.agent_dim
        n = observation.shape[agent_dim]
        feat_shape = observation.shape[agent_dim + 1 :] if agent_dim < -1 else ()
        batch_shape = observation.shape[:agent_dim]
        dtype = (
            observation.dtype
            if observation.dtype.is_floating_point
            else torch.get_default_dtype()
        )
        # distances and weights in at least float32 (half-precision positions included)
        wdtype = torch.promote_types(
            position.dtype if position.dtype.is_floating_point else dtype, torch.float32
        )
        position = position.to(wdtype)

        # "donot_use_mm" computes ||p_i - p_j|| from the differences: exact zeros for
        # coincident agents (the matmul path cancels to ~1e-3 for large teams).
        dist = torch.cdist(position, position, compute_mode="donot_use_mm_for_euclid_dist")
        # out of place throughout, so gradients can flow to observations and positions
        excluded = torch.eye(n, dtype=torch.bool, device=dist.device)  # self
        far = None if self.radius is None else dist >= self.radius
        if far is not None:
            excluded = excluded | far
        if self.weighting == "uniform":
            weights = (~excluded).to(wdtype).expand(dist.shape)
        else:
            floor = max(self.eps, math.sqrt(torch.finfo(wdtype).tiny))
            weights = torch.where(excluded, 0.0, dist.clamp_min(floor).reciprocal())
        if self.count_feature:
            # d_ii = 0 < radius, so the "far" entries are all others
            count = dist.new_full(dist.shape[:-1], n - 1, dtype=dtype)
            if far is not None:
                count = count - far.sum(-1, dtype=dtype)
        total = weights.sum(-1, keepdim=True)
        # rows without neighbours are all-zero: 0 / tiny = 0, the documented zeros
        weights = (weights / total.clamp_min(torch.finfo(wdtype).tiny)).to(dtype)

        flat = observation.to(dtype).reshape(*batch_shape, n, -1)
        out = torch.matmul(weights, flat).reshape(*batch_shape, n, *feat_shape)
        if not self.count_feature:
            return out
        if self.normalize_count is True:
            count = count / max(n - 1, 1)
        elif self.normalize_count is not False:
            count = count / self.normalize_count
        count = count.reshape(*batch_shape, n, *((1,) * len(feat_shape)))
        if feat_shape:
            count = count.expand(*batch_shape, n, *feat_shape[:-1], 1)
            return torch.cat([out, count], dim=-1)
        # agent_dim == -1 (scalar observation per agent): stack value and count
        return torch.stack([out, count], dim=-1)

    # ------------------------------------------------------------ tensordicts
    def _fit_position_dims(self, shape) -> tuple[int, ...]:
        """The shape of the positions that ``position_dims`` reads from an observation of ``shape``."""
        start, stop = self.position_dims
        if len(shape) < 1 or shape[-1] < stop:
            raise ValueError(
                f"MeanFieldTransform: position_dims={self.position_dims} does not fit the "
                f"observation {self.in_keys[0]!r} of shape {tuple(shape)}."
            )
        return (*shape[:-1], stop - start)

    @property
    def _positions(self) -> str:
        if self.position_dims is not None:
            return f"position_dims={self.position_dims}"
        return f"position_key={self.position_key!r}"

    def _check(self, key, shape, pos_shape, env_batch_dims: int = 0) -> None:
        """Raises unless observation ``key`` and the positions have matching shapes (of data or of specs)."""
        agent_dim = self.agent_dim
        if len(shape) < max(2, -agent_dim) or len(shape) + agent_dim < env_batch_dims:
            behind = f" behind the {env_batch_dims} env batch dims" if env_batch_dims else ""
            raise ValueError(
                f"MeanFieldTransform: observation {key!r} of shape {tuple(shape)} has no agent dimension at "
                f"agent_dim={agent_dim}{behind}; expected [*batch, n_agents, *features]."
            )
        if len(pos_shape) < 2 or pos_shape[-1] not in (2, 3):
            raise ValueError(
                f"MeanFieldTransform: {self._positions} must hold 2-D or 3-D positions "
                f"[*batch, n_agents, 2 | 3], got shape {tuple(pos_shape)}."
            )
        if tuple(pos_shape[:-1]) != (*shape[:agent_dim], shape[agent_dim]):
            raise ValueError(
                f"MeanFieldTransform: {self._positions} of shape {tuple(pos_shape)} does not match "
                f"observation {key!r} of shape {tuple(shape)} (agent_dim={agent_dim})."
            )

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        observations = [next_tensordict.get(key, None) for key in self.in_keys]
        missing = [key for key, obs in zip(self.in_keys, observations) if obs is None]
        if missing and not self.missing_tolerance:
            raise _missing(missing[0], next_tensordict.keys(True, True))
        if self.position_dims is not None:
            if observations[0] is None:  # the positions are its features
                return next_tensordict
            self._fit_position_dims(observations[0].shape)
            position = observations[0][..., slice(*self.position_dims)]
        else:
            position = next_tensordict.get(self.position_key, None)
            if position is None:
                if self.missing_tolerance:
                    return next_tensordict
                raise _missing(self.position_key, next_tensordict.keys(True, True))
        present = [
            (key, out, obs)
            for key, out, obs in zip(self.in_keys, self.out_keys, observations)
            if obs is not None
        ]
        for key, _, obs in present:
            self._check(key, obs.shape, position.shape)
        for _, out, obs in present:
            next_tensordict.set(out, self.mean_field(obs, position))
        return next_tensordict

    forward = _call

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        with _set_missing_tolerance(self, True):
            tensordict_reset = self._call(tensordict_reset)
        return tensordict_reset

    # ------------------------------------------------------------------ specs
    def transform_observation_spec(self, observation_spec: TensorSpec) -> TensorSpec:
        if not isinstance(observation_spec, Composite):
            raise TypeError(
                "MeanFieldTransform needs a Composite observation spec holding "
                f"{self.in_keys} and the positions, got {type(observation_spec).__name__}."
            )
        keys = set(observation_spec.keys(True, True))
        for key in (*self.in_keys, self.position_key):
            if key is not None and key not in keys:
                raise _missing(key, keys)
        if self.position_dims is not None:
            pos_shape = self._fit_position_dims(observation_spec[self.in_keys[0]].shape)
        else:
            pos_shape = observation_spec[self.position_key].shape
        for key, out in zip(self.in_keys, self.out_keys):
            spec = observation_spec[key]
            shape = spec.shape
            self._check(key, shape, pos_shape, env_batch_dims=len(observation_spec.shape))
            if self.agent_dim == -1:  # a scalar per agent: (value, count) along a new last dim
                shape = (*shape, 2) if self.count_feature else shape
            else:
                shape = (*shape[:-1], shape[-1] + int(self.count_feature))
            dtype = spec.dtype if spec.dtype.is_floating_point else torch.get_default_dtype()
            observation_spec[out] = Unbounded(shape=shape, dtype=dtype, device=spec.device)
        return observation_spec

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(in_keys={self.in_keys}, out_keys={self.out_keys}, {self._positions}, "
            f"weighting={self.weighting!r}, radius={self.radius}, eps={self.eps}, "
            f"agent_dim={self.agent_dim})"
        )
