"""A proximity fallback for a residual actor: a UAV near another flies the reference action."""
from __future__ import annotations

from typing import Sequence

import torch
from torch import nn

__all__ = ["ProximityShield", "nearest_neighbour_distance", "proximity_fallback"]


def nearest_neighbour_distance(position: torch.Tensor) -> torch.Tensor:
    """Distance from every UAV to the nearest other UAV of its swarm (``inf`` for a lone UAV).

    Args:
        position: ``[*B, n, 3]``.

    Returns:
        ``[*B, n]``.

    Examples:
        >>> import torch
        >>> from torchrl_ctfde.modules.shield import nearest_neighbour_distance
        >>> nearest_neighbour_distance(torch.tensor([[0.0, 0, 0], [3.0, 0, 0], [3.0, 4.0, 0]])).tolist()
        [3.0, 3.0, 4.0]
    """
    n = position.shape[-2]
    if n < 2:
        return position.new_full(position.shape[:-1], float("inf"))
    dist = (position.unsqueeze(-2) - position.unsqueeze(-3)).norm(dim=-1)  # [*B, n, n]
    self_pair = torch.eye(n, dtype=torch.bool, device=position.device)
    return dist.masked_fill(self_pair, float("inf")).amin(-1)


def proximity_fallback(action: torch.Tensor, position: torch.Tensor, radius: float,
                       fallback: torch.Tensor) -> torch.Tensor:
    """``action`` with the UAVs closer than ``radius`` to another UAV flying ``fallback`` instead.

    Args:
        action: ``[*B, n, A]``.
        position: ``[*B, n, 3]``.
        radius: the fallback distance (centre to centre); ``0`` leaves every action.
        fallback: ``[A]``, e.g. the tuned constant a residual actor is centred on.

    Returns:
        ``[*B, n, A]``.

    Examples:
        >>> import torch
        >>> from torchrl_ctfde.modules.shield import proximity_fallback
        >>> p = torch.tensor([[0.0, 0, 0], [0.5, 0, 0], [5.0, 0, 0]])
        >>> proximity_fallback(torch.ones(3, 3), p, 0.8, torch.tensor([0.825, 3.0, 3.0]))[:, 0].tolist()
        [0.824999988079071, 0.824999988079071, 1.0]
    """
    near = (nearest_neighbour_distance(position) < radius).unsqueeze(-1)
    return torch.where(near, fallback.to(action).expand_as(action), action)


class ProximityShield(nn.Module):
    """The last stage of a shielded residual actor: :func:`proximity_fallback` to its center.

    A residual actor (:class:`~torchrl_ctfde.modules.actor_critic.ResidualHead`) moves the tuned
    constant where that pays; near another UAV (within ``radius``, at most the neighbourhood
    radius ``d_nei``, so a UAV decides it from the positions its neighbours broadcast) it flies the
    constant itself, whose contact rate the learned residual would otherwise trade for speed.

    Args:
        fallback: the action flown near another UAV (the residual's center).
        radius: the fallback distance, > 0.

    Examples:
        >>> import torch
        >>> from torchrl_ctfde.modules.shield import ProximityShield
        >>> shield = ProximityShield([0.825, 3.0, 3.0], 0.8)
        >>> p = torch.tensor([[[0.0, 0, 0], [0.5, 0, 0], [5.0, 0, 0]]])
        >>> shield(torch.full((1, 3, 3), 2.0), p)[0, :, 0].tolist()
        [0.824999988079071, 0.824999988079071, 2.0]
    """

    def __init__(self, fallback: Sequence[float], radius: float):
        super().__init__()
        if not radius > 0:
            raise ValueError(f"ProximityShield: radius must be > 0, got {radius!r}.")
        self.register_buffer("fallback", torch.as_tensor(fallback, dtype=torch.float32))
        self.radius = float(radius)

    def forward(self, action: torch.Tensor, position: torch.Tensor) -> torch.Tensor:
        return proximity_fallback(action, position, self.radius, self.fallback)
