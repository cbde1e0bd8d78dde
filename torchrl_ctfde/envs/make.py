"""Factory wiring the CTFDE extended observation onto :class:`UAVPathfindingEnv`."""

from __future__ import annotations

from typing import Any

from torchrl.envs import TransformedEnv

from torchrl_ctfde.validation import require

__all__ = ["MEAN_FIELD_COUNT_SCALE", "make_uav_env"]

#: The mean field's neighbour count is divided by this fixed number (not by ``n_uavs - 1``), so
#: the feature means the same at every swarm size: four neighbours read 1.0 at U6 as at U48.
MEAN_FIELD_COUNT_SCALE = 4.0


def make_uav_env(
    mode: str = "ctfde",
    mean_field: bool = True,
    weighting: str = "inverse_distance",
    radius: float | str | None = "d_nei",
    *,
    mean_field_kwargs: dict[str, Any] | None = None,
    **env_kwargs: Any,
) -> TransformedEnv:
    """Builds a :class:`~torchrl_ctfde.envs.UAVPathfindingEnv`, with the CTFDE mean field if asked.

    With ``mean_field=True`` the :class:`~torchrl.envs.TransformedEnv` carries the
    extended observation of :meth:`~torchrl_ctfde.policy_spec.MeanFieldSpec.transform`
    (neighbour count over :data:`MEAN_FIELD_COUNT_SCALE`) in place of
    ``("agents", "observation")``, the CTFDE actor input of eq. (7.1); with
    ``mean_field=False`` it has no transform (same return type either way).

    Args:
        mode (str, optional): ``"ctfde"`` (default) or ``"ctpde"``, passed to the env.
        mean_field (bool, optional): append the mean-field transform. Defaults to ``True``.
        weighting (str, optional): ``"inverse_distance"`` (the paper, default) or
            ``"uniform"`` (plain mean field, for the ablation).
        radius (float or str, optional): neighbourhood radius of the mean field;
            ``"d_nei"`` (default) uses the env's neighbourhood radius
            ``env.scenario.d_nei`` (the UAVs a UAV communicates with: what training and
            :func:`~torchrl_ctfde.policy_spec.make_policy_env` use); ``None`` uses every other UAV.

    Keyword Args:
        mean_field_kwargs (dict, optional): further
            :class:`~torchrl_ctfde.transforms.MeanFieldTransform` arguments
            (``eps``, ``normalize_count``, ``count_feature``, keys...).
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
    """
    # imported here: torchrl_ctfde.envs re-exports this module
    from torchrl_ctfde.envs import UAVPathfindingEnv
    from torchrl_ctfde.policy_spec import MeanFieldSpec

    require(not isinstance(radius, str) or radius == "d_nei", "make_uav_env: radius",
            "a positive float, None or 'd_nei'", radius)
    if mean_field_kwargs and not mean_field:
        raise ValueError("make_uav_env: mean_field_kwargs were given but mean_field=False.")
    base = UAVPathfindingEnv(mode=mode, **env_kwargs)
    if not mean_field:
        return TransformedEnv(base)
    if radius == "d_nei":
        radius = float(base.scenario.d_nei)
    extra = dict(mean_field_kwargs or {})
    settings = {k: extra.pop(k) for k in MeanFieldSpec.__dataclass_fields__ if k in extra}
    spec = MeanFieldSpec(**{"radius": radius, "weighting": weighting, "normalize_count": MEAN_FIELD_COUNT_SCALE, **settings})
    return TransformedEnv(base, spec.transform(**extra))
