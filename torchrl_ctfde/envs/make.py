"""The one env factory: :class:`UAVPathfindingEnv` with the CTFDE extended observation (:class:`MeanFieldSpec`)
and the neighbour-set layout (:class:`~torchrl_ctfde.transforms.NeighbourSetTransform`)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Optional

from torchrl.envs import TransformedEnv
from torchrl.envs.transforms import CatTensors, Compose

from torchrl_ctfde.envs.uav_env import UAVPathfindingEnv
from torchrl_ctfde.transforms.mean_field import MeanFieldTransform
from torchrl_ctfde.validation import WEIGHTINGS, check_choice, check_int, require

__all__ = ["MEAN_FIELD_COUNT_SCALE", "MeanFieldSpec", "make_uav_env"]

#: The mean field's neighbour count is divided by this fixed number (not by ``n_uavs - 1``), so
#: the feature means the same at every swarm size: four neighbours read 1.0 at U6 as at U48.
MEAN_FIELD_COUNT_SCALE = 4.0


@dataclass(frozen=True)
class MeanFieldSpec:
    """The CTFDE mean field a policy reads (:class:`~torchrl_ctfde.transforms.MeanFieldTransform` settings).

    Args:
        radius: neighbourhood radius in metres; ``None`` averages over every other UAV.
        weighting: ``"inverse_distance"`` (the paper) or ``"uniform"`` (the ablation).
        normalize_count: the neighbour count feature is divided by this (``True``: by ``n - 1``);
            defaults to :data:`MEAN_FIELD_COUNT_SCALE`.
        eps: distance regulariser of the inverse-distance weights.
        count_feature: append the neighbour count to the mean field.
    """

    radius: Optional[float] = None
    weighting: str = "inverse_distance"
    normalize_count: Any = MEAN_FIELD_COUNT_SCALE
    eps: float = 1e-3
    count_feature: bool = True

    def __post_init__(self):
        check_choice("mean_field.weighting", self.weighting, WEIGHTINGS)
        require(self.radius is None or (isinstance(self.radius, (int, float)) and self.radius > 0),
                "mean_field.radius", "> 0 or None (every other UAV)", self.radius)

    def transform(self, **overrides) -> Compose:
        """The extended observation of these settings: the one place it is built.

        A :class:`~torchrl_ctfde.transforms.MeanFieldTransform` writing only its out-key
        (``("agents", "mean_field_observation")``: ``z~^i`` and the count) composed with
        :class:`~torchrl.envs.transforms.CatTensors`, which writes ``(z^i, z~^i, count)`` in place
        of ``("agents", "observation")`` (compose it once: it reads what it overwrites).
        ``overrides`` changes any transform argument (``in_keys``, ``position_key``...).

        Returns:
            a :class:`~torchrl.envs.transforms.Compose`; ``[0]`` is the mean-field transform.

        Examples:
            >>> t = MeanFieldSpec(radius=2.0).transform()
            >>> t[0].radius, t[1].out_keys
            (2.0, [('agents', 'observation')])
        """
        mean_field = MeanFieldTransform(**{**dataclasses.asdict(self), **overrides})
        # sort=False: z^i first, the order the actor was trained on
        cats = [CatTensors([key, out], out_key=key, sort=False, del_keys=False)
                for key, out in zip(mean_field.in_keys, mean_field.out_keys)]
        return Compose(mean_field, *cats)


def make_uav_env(
    mode: str = "ctfde",
    mean_field: bool | MeanFieldSpec | None = True,
    weighting: str = "inverse_distance",
    radius: float | str | None = "d_nei",
    *,
    mean_field_kwargs: dict[str, Any] | None = None,
    neighbours: int = 0,
    **env_kwargs: Any,
) -> TransformedEnv:
    """Builds a :class:`~torchrl_ctfde.envs.UAVPathfindingEnv`, with the CTFDE mean field and the neighbour set if asked.

    With a mean field the :class:`~torchrl.envs.TransformedEnv` carries the extended observation
    of :meth:`MeanFieldSpec.transform` (neighbour count over :data:`MEAN_FIELD_COUNT_SCALE`) in
    place of ``("agents", "observation")``, the CTFDE actor input of eq. (7.1). With
    ``neighbours=k`` a :class:`~torchrl_ctfde.transforms.NeighbourSetTransform` of ``k`` slots on
    the env's scenario comes after it, writing ``("agents", "neighbour_set")`` and
    ``("agents", "path_share")`` next to the observation (the input of
    :func:`~torchrl_ctfde.modules.make_neighbour_set_actor`). With neither the env has no
    transform (same return type either way).

    Args:
        mode (str, optional): ``"ctfde"`` (default) or ``"ctpde"``, passed to the env.
        mean_field (bool or MeanFieldSpec, optional): ``True`` (default) appends the mean field
            of ``weighting``, ``radius`` and ``mean_field_kwargs``; a :class:`MeanFieldSpec`
            appends that one (it carries its own settings; what
            :func:`~torchrl_ctfde.policy_spec.make_policy_env` passes).
        weighting (str, optional): ``"inverse_distance"`` (the paper, default) or
            ``"uniform"`` (plain mean field, for the ablation).
        radius (float or str, optional): neighbourhood radius of the mean field;
            ``"d_nei"`` (default) uses the env's neighbourhood radius
            ``env.scenario.d_nei`` (the UAVs a UAV communicates with, as in training);
            ``None`` uses every other UAV.

    Keyword Args:
        mean_field_kwargs (dict, optional): further
            :class:`~torchrl_ctfde.transforms.MeanFieldTransform` arguments
            (``eps``, ``normalize_count``, ``count_feature``, keys...), with ``mean_field=True``.
        neighbours (int, optional): neighbour slots of the neighbour-set layout; ``0`` (default):
            no neighbour set.
        **env_kwargs: passed to :class:`~torchrl_ctfde.envs.UAVPathfindingEnv`
            (``num_envs``, ``n_uavs``, ``n_targets``, ``seed``, ``device``...).

    Returns:
        TransformedEnv: the wrapped env.

    Examples:
        >>> from torchrl.envs import check_env_specs
        >>> from torchrl_ctfde.envs.make import make_uav_env
        >>> env = make_uav_env(num_envs=4, n_uavs=6, n_targets=4, seed=0)
        >>> check_env_specs(env)
        >>> base_dim = env.base_env.observation_spec["agents", "observation"].shape[-1]
        >>> env.observation_spec["agents", "observation"].shape[-1] == 2 * base_dim + 1
        True
        >>> env.transform[0].radius == env.base_env.scenario.d_nei  # the default, as in training
        True
        >>> everyone = make_uav_env(radius=None, num_envs=4, n_uavs=6, n_targets=4)
        >>> ablation = make_uav_env(weighting="uniform", num_envs=4, n_uavs=6, n_targets=4)
        >>> ctpde = make_uav_env(mode="ctpde", mean_field=False, num_envs=4, n_uavs=6, n_targets=4)
        >>> make_uav_env(mean_field=MeanFieldSpec(radius=1.5), num_envs=4).transform[0].radius
        1.5
        >>> sets = make_uav_env(mean_field=False, neighbours=3, num_envs=4, n_uavs=6, n_targets=4)
        >>> sets.observation_spec["agents", "neighbour_set"].shape, sets.transform[0].radius
        (torch.Size([4, 6, 3, 7]), 2.0)
    """
    require(not isinstance(radius, str) or radius == "d_nei", "make_uav_env: radius",
            "a positive float, None or 'd_nei'", radius)
    if mean_field_kwargs and mean_field is not True:
        raise ValueError(f"make_uav_env: mean_field_kwargs were given but mean_field={mean_field!r}.")
    if isinstance(mean_field, MeanFieldSpec) and (weighting, radius) != ("inverse_distance", "d_nei"):
        raise ValueError("make_uav_env: weighting and radius go with mean_field=True; a MeanFieldSpec has its own.")
    neighbours = check_int("make_uav_env: neighbours", neighbours, minimum=0)
    base = UAVPathfindingEnv(mode=mode, **env_kwargs)
    env = TransformedEnv(base)
    if mean_field:
        extra = dict(mean_field_kwargs or {})
        if mean_field is True:
            settings = {k: extra.pop(k) for k in MeanFieldSpec.__dataclass_fields__ if k in extra}
            radius = float(base.scenario.d_nei) if radius == "d_nei" else radius
            mean_field = MeanFieldSpec(**{"radius": radius, "weighting": weighting, **settings})
        env.append_transform(mean_field.transform(**extra))
    if neighbours:
        # imported here: transforms.neighbour_set imports envs.scenario, whose package imports this module
        from torchrl_ctfde.transforms.neighbour_set import NeighbourSetTransform

        env.append_transform(NeighbourSetTransform(k=neighbours, scenario=base.scenario))
    return env
