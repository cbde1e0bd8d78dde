"""The per-UAV observation of eq. (7), shared by the env, planners and the deployment runtime."""
from __future__ import annotations

import math
from typing import Sequence

import torch

from torchrl_ctfde.envs.scenario import OBSERVATION_LAYOUTS
from torchrl_ctfde.validation import check_choice

__all__ = ["build_observation", "observation_dim", "scenario_observation"]


def observation_dim(n_slots: int) -> int:
    """Size of the observation with ``n_slots`` hazard slots: ``12 + 4 n_slots``."""
    return 12 + 4 * n_slots


def build_observation(
    position: torch.Tensor,
    start: torch.Tensor,
    goal: torch.Tensor,
    velocity: torch.Tensor,
    hazard_position: torch.Tensor,
    hazard_mask: torch.Tensor,
    n_slots: int,
    hazard_distance: torch.Tensor | None = None,
    *,
    d_nei: float,
    layout: str = "relative",
    world_low: Sequence[float] = (-5.0, -5.0, 0.0),
    world_high: Sequence[float] = (5.0, 5.0, 4.0),
    v0: float = 1.0,
) -> torch.Tensor:
    """``z^i = (p^i, p^{i,s}, p^{i,e}, v^i, hazards)`` for every UAV.

    The hazard part lists the ``n_slots`` nearest hazards within ``d_nei`` (the neighbouring
    hazards of eq. 7), nearest first, each as its centre relative to the UAV and a presence flag;
    empty slots are zeros.

    Layouts (same size, ``12 + 4 n_slots``, same order of the parts):

    * ``"relative"`` (default): every part is scale-normalised so that its entries are of order
      one whatever the arena. With the world box's centre ``c``, half-extents ``e`` and length
      scale ``L = max(e)``: position ``(p - c) / e`` (in ``[-1, 1]`` inside the box; it still tells
      the altitude band and the walls), start ``(p^s - p) / L``, goal ``(p^e - p) / L``, velocity
      ``v / V0`` and each hazard ``(p^k - p) / d_nei`` (in the unit ball). The goal- and
      hazard-relative quantities a policy needs are then inputs, not differences of large
      inputs, and a mean field over neighbours averages relative quantities.
    * ``"absolute"``: eq. (7) read literally, world coordinates in metres (hazards relative
      to the UAV, unscaled).

    Args:
        position, start, goal, velocity: ``[*B, n, 3]``.
        hazard_position: ``[*B, K, 3]``; hazard_mask: ``[*B, K]`` bool (slots in use).
        n_slots: hazard slots in the observation.
        hazard_distance: ``[*B, n, K]`` UAV-hazard distances if already computed.
        d_nei: neighbourhood radius.
        layout: ``"relative"`` or ``"absolute"``.
        world_low, world_high: corners of the world box (``"relative"`` only).
        v0: speed of the goal flow (``"relative"`` only).

    Returns:
        ``[*B, n, 12 + 4 n_slots]``.

    Examples:
        >>> import torch
        >>> from torchrl_ctfde.envs.observation import build_observation
        >>> p = torch.zeros(1, 2, 3)
        >>> hz = torch.tensor([[[1.0, 0.0, 0.0], [9.0, 0.0, 0.0]]])
        >>> z = build_observation(p, p, p, p, hz, torch.tensor([[True, True]]), d_nei=2.0, n_slots=2,
        ...                       layout="absolute")
        >>> z[0, 0, 12:].tolist()  # hazard 1 is a neighbour, hazard 2 is too far
        [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0]
        >>> z = build_observation(p, p, p + 5.0, p, hz, torch.tensor([[True, True]]), d_nei=2.0, n_slots=2)
        >>> z[0, 0, 6:9].tolist(), z[0, 0, 12:15].tolist()  # goal over L = 5 m, hazard over d_nei
        ([1.0, 1.0, 1.0], [0.5, 0.0, 0.0])
    """
    if layout not in OBSERVATION_LAYOUTS:  # the message only off the hot path
        check_choice("layout", layout, OBSERVATION_LAYOUTS)
    if layout == "relative":
        low = torch.as_tensor(world_low, dtype=position.dtype, device=position.device)
        high = torch.as_tensor(world_high, dtype=position.dtype, device=position.device)
        centre, half = 0.5 * (low + high), 0.5 * (high - low)
        inv_l = 1.0 / max(0.5 * (h - lo) for lo, h in zip(world_low, world_high))
        parts = [(position - centre) / half, (start - position) * inv_l, (goal - position) * inv_l, velocity / v0]
        hazard_scale = 1.0 / d_nei
    else:
        parts = [position, start, goal, velocity]
        hazard_scale = 1.0
    if n_slots:
        rel = hazard_position.unsqueeze(-3) - position.unsqueeze(-2)  # [*B, n, K, 3]
        dist = rel.norm(dim=-1) if hazard_distance is None else hazard_distance
        near = hazard_mask.unsqueeze(-2) & (dist < d_nei)
        key = torch.where(near, dist, torch.full_like(dist, math.inf))
        k = min(n_slots, key.shape[-1])
        order = key.argsort(-1)[..., :k]
        present = torch.gather(near, -1, order)
        rel = torch.gather(rel, -2, order.unsqueeze(-1).expand(*order.shape, 3)) * present.unsqueeze(-1)
        if hazard_scale != 1.0:
            rel = rel * hazard_scale
        if k < n_slots:  # fewer hazard slots than observed slots: pad
            rel = torch.cat([rel, rel.new_zeros(*rel.shape[:-2], n_slots - k, 3)], -2)
            present = torch.cat([present, present.new_zeros(*present.shape[:-1], n_slots - k)], -1)
        parts += [rel.flatten(-2), present.to(position.dtype)]
    return torch.cat(parts, -1)


def scenario_observation(cfg, *tensors: torch.Tensor, **kwargs) -> torch.Tensor:
    """:func:`build_observation` with the layout and scales of a :class:`~torchrl_ctfde.envs.ScenarioConfig`.

    What the env, the planners and the runtimes call, so they all observe alike. ``tensors`` and
    ``kwargs``: the arguments of :func:`build_observation` from ``position`` to ``hazard_distance``.
    """
    return build_observation(*tensors, d_nei=cfg.d_nei, layout=cfg.observation, world_low=cfg.world_low,
                             world_high=cfg.world_high, v0=cfg.v0, **kwargs)
