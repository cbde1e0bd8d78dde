"""Distance-weighted mean-field observation (CTFDE extended observation, eq. (7.1))."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase, unravel_key
from tensordict.utils import NestedKey
from torchrl.data.tensor_specs import Composite, TensorSpec, Unbounded
from torchrl.envs.transforms import Transform
from torchrl.envs.transforms.utils import _set_missing_tolerance

__all__ = ["MeanFieldTransform"]

_WEIGHTINGS = ("inverse_distance", "uniform")
_DEFAULT_OBS_KEY = ("agents", "observation")
_DEFAULT_POS_KEY = ("agents", "position")
_DEFAULT_OUT_KEY = ("agents", "mean_field_observation")


def _as_key_list(keys, name: str) -> list[NestedKey]:
    if isinstance(keys, (str, tuple)):
        keys = [keys]
    try:
        keys = [unravel_key(key) for key in keys]
    except Exception as err:
        raise ValueError(
            f"MeanFieldTransform: {name} must be a nested key or a sequence of nested keys, got {keys!r}."
        ) from err
    if not keys:
        raise ValueError(f"MeanFieldTransform: {name} must not be empty.")
    return keys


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
    ``out[..., -1]`` is the number of neighbours :math:`|\mathcal{N}^i|`,
    divided by ``n_agents - 1`` when ``normalize_count=True`` (the default, so
    it lies in ``[0, 1]``). An agent without neighbours gets
    :math:`\tilde z^i = 0` and a count of 0, so a policy can tell "nobody
    around" from "neighbours whose mean observation is zero". The count is not
    part of eq. (7.1): ``count_feature=False`` drops it and gives the
    paper's :math:`z^i_{ext} = (z^i, \tilde z^i)` exactly. The count divided by
    ``n_agents - 1`` is the fraction of teammates in the neighbourhood, which
    means something else in a team of 12 than in a team of 6; a policy that
    must carry over across team sizes should see the raw count
    (``normalize_count=False``) or the count over a fixed number
    (``normalize_count=4.0``: four neighbours read 1.0 in any team), which is
    what this library's envs use.

    Coincident agents: distances are floored at ``eps`` before inversion, so two
    agents at the same position (or closer than ``eps``) give each other the
    finite weight ``1 / eps`` (in practice the coincident neighbour dominates
    the mean). The floor is never lower than the square root of the smallest
    normal number of the computation dtype, so the weights stay finite.

    With ``concat=True`` the *extended observation*
    :math:`z^i_{ext} = (z^i, \tilde z^i, |\mathcal{N}^i|)` is also written, by
    default in place of the observation (``concat_keys`` picks other keys), so
    a policy reading the observation key sees the CTFDE input unchanged. When
    the observation is overwritten, do not apply the transform a second time to
    data it already produced (e.g. an env rollout stored in a replay buffer
    that carries this transform): the concatenation would be applied twice.

    All agents are processed at once: pairwise distances by ``torch.cdist`` (in
    its difference-based mode, exact for coincident agents) and the weighted
    mean by a batched matrix product, with any number of leading batch
    dimensions, on any device. The transform is stateless; its inverse is the
    identity.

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
        concat (bool, optional): also write the concatenation
            ``cat([z, mean_field], -1)``. Defaults to ``False``.
        concat_keys (NestedKey or sequence of NestedKey, optional): where the
            concatenations go, one per in_key. Defaults to the in_keys
            themselves (the observation is replaced by the extended one).
            Giving ``concat_keys`` implies ``concat=True``.
        count_feature (bool, optional): append the neighbour count. Defaults to
            ``True``.
        normalize_count (bool or float, optional): ``True`` divides the count
            by ``n_agents - 1``; a positive number divides it by that fixed
            number (the same meaning at every team size); ``False`` keeps the
            raw count. Defaults to ``True``.

    Raises:
        ValueError: bad parameters (unknown weighting, non-positive radius or
            eps, positive agent_dim, both position sources...), a position whose
            last dimension is not 2 or 3, or an observation without an agent
            dimension.
        KeyError: an in_key or the position key is missing from the data or
            from the observation spec.

    Examples:
        >>> import torch
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl_ctfde.envs import UAVPathfindingEnv
        >>> from torchrl_ctfde.transforms import MeanFieldTransform
        >>> base = UAVPathfindingEnv(num_envs=4, n_uavs=6, n_targets=4, mode="ctfde", seed=0)
        >>> env = TransformedEnv(base, MeanFieldTransform(radius=5.0, concat=True))
        >>> obs_dim = base.observation_spec["agents", "observation"].shape[-1]
        >>> td = env.rollout(3)
        >>> td["next", "agents", "mean_field_observation"].shape == (4, 3, 6, obs_dim + 1)
        True
        >>> td["next", "agents", "observation"].shape == (4, 3, 6, 2 * obs_dim + 1)
        True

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
        concat: bool = False,
        concat_keys: NestedKey | Sequence[NestedKey] | None = None,
        count_feature: bool = True,
        normalize_count: bool | float = True,
    ):
        in_keys = _as_key_list(
            _DEFAULT_OBS_KEY if in_keys is None else in_keys, "in_keys"
        )
        if out_keys is None:
            if len(in_keys) == 1:
                out_keys = [_DEFAULT_OUT_KEY]
            else:
                out_keys = [
                    (*key[:-1], f"{key[-1]}_mean_field")
                    if isinstance(key, tuple)
                    else f"{key}_mean_field"
                    for key in in_keys
                ]
        out_keys = _as_key_list(out_keys, "out_keys")
        if len(out_keys) != len(in_keys):
            raise ValueError(
                f"MeanFieldTransform: out_keys ({out_keys}) must have one key per in_key ({in_keys})."
            )

        if weighting not in _WEIGHTINGS:
            raise ValueError(
                f"MeanFieldTransform: weighting must be one of {_WEIGHTINGS}, got {weighting!r}."
            )
        if radius is not None:
            radius = float(radius)
            if not radius > 0:
                raise ValueError(
                    f"MeanFieldTransform: radius must be a positive number or None, got {radius}."
                )
        eps = float(eps)
        if not (eps > 0 and math.isfinite(eps)):
            raise ValueError(
                f"MeanFieldTransform: eps must be a positive finite number, got {eps}."
            )
        if not isinstance(agent_dim, int) or agent_dim >= 0:
            raise ValueError(
                f"MeanFieldTransform: agent_dim must be a negative int (counted from the "
                f"last dimension, so leading batch dimensions are free), got {agent_dim!r}."
            )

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
            if start < 0 or stop - start not in (2, 3):
                raise ValueError(
                    f"MeanFieldTransform: position_dims={position_dims!r} must be a non-negative "
                    f"(start, stop) slice of 2 or 3 features (2-D or 3-D positions)."
                )
            if agent_dim != -2:
                raise ValueError(
                    "MeanFieldTransform: position_dims requires agent_dim=-2 "
                    f"(observations [*batch, n_agents, features]), got agent_dim={agent_dim}."
                )
            position_dims = (start, stop)
        else:
            position_key = unravel_key(
                _DEFAULT_POS_KEY if position_key is None else position_key
            )

        if concat_keys is not None:
            concat = True
        if concat and agent_dim == -1:
            raise ValueError(
                "MeanFieldTransform: concat is not supported with agent_dim=-1 "
                "(one scalar per agent: there is no feature dimension to concatenate along)."
            )
        if concat:
            concat_keys = _as_key_list(
                in_keys if concat_keys is None else concat_keys, "concat_keys"
            )
            if len(concat_keys) != len(in_keys):
                raise ValueError(
                    f"MeanFieldTransform: concat_keys ({concat_keys}) must have one key per in_key ({in_keys})."
                )
        else:
            concat_keys = []
        written = list(out_keys) + list(concat_keys)
        if position_key is not None and position_key in written:
            raise ValueError(
                f"MeanFieldTransform: the position key {position_key!r} cannot be overwritten by an output."
            )
        if len(set(out_keys)) != len(out_keys) or any(k in concat_keys for k in out_keys):
            raise ValueError(
                f"MeanFieldTransform: out_keys {out_keys} and concat_keys {concat_keys} must all differ."
            )

        super().__init__(in_keys=in_keys, out_keys=out_keys)
        self.position_key = position_key
        self.position_dims = position_dims
        self.weighting = weighting
        self.radius = radius
        self.eps = eps
        self.agent_dim = agent_dim
        self.concat = bool(concat)
        self.concat_keys = concat_keys
        self.count_feature = bool(count_feature)
        if not isinstance(normalize_count, bool):
            try:
                normalize_count = float(normalize_count)
            except (TypeError, ValueError) as err:
                raise ValueError(
                    f"MeanFieldTransform: normalize_count must be a bool or a positive number, got {normalize_count!r}."
                ) from err
            if not (math.isfinite(normalize_count) and normalize_count > 0):
                raise ValueError(
                    f"MeanFieldTransform: normalize_count must be a bool or a positive finite number, got {normalize_count!r}."
                )
        self.normalize_count = normalize_count

    # ------------------------------------------------------------------ maths
    def _extra_features(self) -> int:
        return 1 if self.count_feature else 0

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
    def _get_position(
        self, tensordict: TensorDictBase, observation: torch.Tensor | None
    ) -> torch.Tensor:
        if self.position_dims is not None:
            start, stop = self.position_dims
            if observation.shape[-1] < stop:
                raise ValueError(
                    f"MeanFieldTransform: position_dims={self.position_dims} does not fit the "
                    f"observation {self.in_keys[0]!r} of shape {tuple(observation.shape)}."
                )
            return observation[..., start:stop]
        position = tensordict.get(self.position_key, None)
        if position is None:
            raise KeyError(
                f"MeanFieldTransform: position key {self.position_key!r} not found in the tensordict "
                f"(keys: {sorted(map(str, tensordict.keys(True, True)))})."
            )
        return position

    def _position_name(self) -> str:
        if self.position_dims is not None:
            return f"position_dims={self.position_dims}"
        return f"position key {self.position_key!r}"

    def _check(self, key, observation: torch.Tensor, position: torch.Tensor) -> None:
        agent_dim = self.agent_dim
        if observation.ndim < max(2, -agent_dim):
            raise ValueError(
                f"MeanFieldTransform: observation {key!r} of shape {tuple(observation.shape)} has no "
                f"agent dimension at agent_dim={agent_dim}; expected [*batch, n_agents, *features]."
            )
        if position.ndim < 2 or position.shape[-1] not in (2, 3):
            raise ValueError(
                f"MeanFieldTransform: {self._position_name()} must hold 2-D or 3-D positions "
                f"[*batch, n_agents, 2 | 3], got shape {tuple(position.shape)}."
            )
        if (
            position.shape[-2] != observation.shape[agent_dim]
            or position.shape[:-2] != observation.shape[:agent_dim]
        ):
            raise ValueError(
                f"MeanFieldTransform: {self._position_name()} of shape {tuple(position.shape)} does not match "
                f"observation {key!r} of shape {tuple(observation.shape)} (agent_dim={agent_dim})."
            )

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        observations = [next_tensordict.get(key, None) for key in self.in_keys]
        missing = [key for key, obs in zip(self.in_keys, observations) if obs is None]
        if missing and not self.missing_tolerance:
            raise KeyError(
                f"MeanFieldTransform: observation key {missing[0]!r} not found in the tensordict "
                f"(keys: {sorted(map(str, next_tensordict.keys(True, True)))})."
            )
        if self.position_dims is not None:
            # positions come from the raw first observation, before any concatenation
            if observations[0] is None:
                return next_tensordict
            position = self._get_position(next_tensordict, observations[0])
        elif len(missing) == len(observations):
            return next_tensordict
        else:
            position = next_tensordict.get(self.position_key, None)
            if position is None:
                if self.missing_tolerance:
                    return next_tensordict
                position = self._get_position(next_tensordict, None)  # raises KeyError
        results = []
        for key, obs in zip(self.in_keys, observations):
            if obs is None:
                results.append(None)
                continue
            self._check(key, obs, position)
            results.append(self.mean_field(obs, position))
        for i, (obs, mf) in enumerate(zip(observations, results)):
            if mf is None:
                continue
            next_tensordict.set(self.out_keys[i], mf)
            if self.concat:
                next_tensordict.set(
                    self.concat_keys[i], torch.cat([obs.to(mf.dtype), mf], dim=-1)
                )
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
        env_batch_dims = len(observation_spec.shape)
        agent_dim = self.agent_dim
        if self.position_key is not None:
            if self.position_key not in keys:
                raise KeyError(
                    f"MeanFieldTransform: position key {self.position_key!r} is not in the "
                    f"observation spec (keys: {sorted(map(str, keys))})."
                )
            pos_shape = observation_spec[self.position_key].shape
            if len(pos_shape) < 2 or pos_shape[-1] not in (2, 3):
                raise ValueError(
                    f"MeanFieldTransform: position key {self.position_key!r} must hold 2-D or 3-D "
                    f"positions [*batch, n_agents, 2 | 3], got spec shape {tuple(pos_shape)}."
                )
        new_specs = {}
        for i, key in enumerate(self.in_keys):
            if key not in keys:
                raise KeyError(
                    f"MeanFieldTransform: observation key {key!r} is not in the observation spec "
                    f"(keys: {sorted(map(str, keys))})."
                )
            spec = observation_spec[key]
            shape = spec.shape
            if len(shape) < max(2, -agent_dim) or len(shape) + agent_dim < env_batch_dims:
                raise ValueError(
                    f"MeanFieldTransform: observation {key!r} of spec shape {tuple(shape)} has no "
                    f"agent dimension at agent_dim={agent_dim} (env batch size "
                    f"{tuple(observation_spec.shape)}); expected [*batch, n_agents, *features]."
                )
            if self.position_dims is not None and shape[-1] < self.position_dims[1]:
                raise ValueError(
                    f"MeanFieldTransform: position_dims={self.position_dims} does not fit the "
                    f"observation {key!r} of spec shape {tuple(shape)}."
                )
            if self.position_key is not None:
                pos_shape = observation_spec[self.position_key].shape
                if pos_shape[-2] != shape[agent_dim]:
                    raise ValueError(
                        f"MeanFieldTransform: position key {self.position_key!r} has "
                        f"{pos_shape[-2]} agents but observation {key!r} has {shape[agent_dim]}."
                    )
            dtype = spec.dtype if spec.dtype.is_floating_point else torch.get_default_dtype()
            extra = self._extra_features()
            if agent_dim == -1:
                mf_shape = (*shape, 1 + extra) if extra else tuple(shape)
                base_last = 1
            else:
                mf_shape = (*shape[:-1], shape[-1] + extra)
                base_last = shape[-1]
            new_specs[self.out_keys[i]] = Unbounded(
                shape=mf_shape, dtype=dtype, device=spec.device
            )
            if self.concat:
                new_specs[self.concat_keys[i]] = Unbounded(
                    shape=(*shape[:-1], base_last + mf_shape[-1]),
                    dtype=dtype,
                    device=spec.device,
                )
        for key, spec in new_specs.items():
            observation_spec[key] = spec
        return observation_spec

    def __repr__(self) -> str:
        pos = (
            f"position_dims={self.position_dims}"
            if self.position_dims is not None
            else f"position_key={self.position_key}"
        )
        concat = f", concat_keys={self.concat_keys}" if self.concat else ""
        return (
            f"{type(self).__name__}(in_keys={self.in_keys}, out_keys={self.out_keys}, {pos}, "
            f"weighting={self.weighting!r}, radius={self.radius}, eps={self.eps}, "
            f"agent_dim={self.agent_dim}{concat})"
        )
