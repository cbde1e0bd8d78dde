"""The per-UAV observation of eq. (7), shared by the env, planners and the deployment runtime."""
from __future__ import annotations

import math

import torch

__all__ = ["build_observation", "observation_dim"]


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
    d_nei: float,
    n_slots: int,
    hazard_distance: torch.Tensor | None = None,
) -> torch.Tensor:
    """``z^i = (p^i, p^{i,s}, p^{i,e}, v^i, hazards)`` for every UAV.

    The hazard part lists the ``n_slots`` nearest hazards within ``d_nei`` (the neighbouring
    hazards of eq. 7), nearest first, each as its centre relative to the UAV and a presence flag;
    empty slots are zeros.

    Args:
        position, start, goal, velocity: ``[*B, n, 3]``.
        hazard_position: ``[*B, K, 3]``; hazard_mask: ``[*B, K]`` bool (slots in use).
        d_nei: neighbourhood radius.
        n_slots: hazard slots in the observation.
        hazard_distance: ``[*B, n, K]`` UAV-hazard distances if already computed.

    Returns:
        ``[*B, n, 12 + 4 n_slots]``.

    Examples:
        >>> import torch
        >>> from torchrl_ctfde.envs.observation import build_observation
        >>> p = torch.zeros(1, 2, 3)
        >>> hz = torch.tensor([[[1.0, 0.0, 0.0], [9.0, 0.0, 0.0]]])
        >>> z = build_observation(p, p, p, p, hz, torch.tensor([[True, True]]), d_nei=2.0, n_slots=2)
        >>> z[0, 0, 12:].tolist()  # hazard 1 is a neighbour, hazard 2 is too far
        [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0]
    """
    parts = [position, start, goal, velocity]
    if n_slots:
        rel = hazard_position.unsqueeze(-3) - position.unsqueeze(-2)  # [*B, n, K, 3]
        dist = rel.norm(dim=-1) if hazard_distance is None else hazard_distance
        near = hazard_mask.unsqueeze(-2) & (dist < d_nei)
        key = torch.where(near, dist, torch.full_like(dist, math.inf))
        k = min(n_slots, key.shape[-1])
        order = key.argsort(-1)[..., :k]
        present = torch.gather(near, -1, order)
        rel = torch.gather(rel, -2, order.unsqueeze(-1).expand(*order.shape, 3)) * present.unsqueeze(-1)
        if k < n_slots:  # fewer hazard slots than observed slots: pad
            rel = torch.cat([rel, rel.new_zeros(*rel.shape[:-2], n_slots - k, 3)], -2)
            present = torch.cat([present, present.new_zeros(*present.shape[:-1], n_slots - k)], -1)
        parts += [rel.flatten(-2), present.to(position.dtype)]
    return torch.cat(parts, -1)
