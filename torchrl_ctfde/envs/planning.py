"""One IFDS planning step for a swarm: the obstacle set of every UAV and its next position command.

Shared by :class:`UAVPathfindingEnv` and the deployment runtime, so that a UAV in the field plans
exactly what it was trained on.
"""
from __future__ import annotations

import torch

from torchrl_ctfde.envs.ifds import ifds_flow
from torchrl_ctfde.envs.scenario import ScenarioConfig

__all__ = ["obstacle_flow", "swarm_ifds_command"]


def swarm_ifds_command(
    cfg: ScenarioConfig,
    position: torch.Tensor,
    velocity: torch.Tensor,
    goal: torch.Tensor,
    action: torch.Tensor,
    hazard_position: torch.Tensor,
    hazard_mask: torch.Tensor,
    *,
    local: bool | torch.Tensor = True,
    parked: torch.Tensor | None = None,
    hazard_radius: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Next position command of every UAV of every swarm (eq. 9.2).

    UAV ``i``'s obstacles are the other UAVs (collision radius ``2 rho_u``, moving with their
    velocity) and the hazards within ``d_nei`` (radius ``rho_u + rho_o``, static), each sphere grown by
    ``cfg.ifds_margin`` (default 0). With
    ``local=True`` (CTFDE, or a CTPDE UAV cut off from the planner) only the UAVs within ``d_nei``
    count; with ``local=False`` (the CTPDE centralised planner) every other UAV does.

    Args:
        cfg: scenario constants.
        position, velocity, goal, action: ``[*B, n, 3]``.
        hazard_position: ``[*B, K, 3]``; hazard_mask: ``[*B, K]`` bool.
        local: bool, or ``[*B, n, 1]`` bool per UAV.
        parked: ``[*B, n]`` bool, UAVs that hold their position (arrived).
        hazard_radius: ``[*B, K]`` radius of each hazard (its obstacle radius is then
            ``rho_u + hazard_radius``); default ``cfg.rho_o`` for every hazard.

    Returns:
        ``(command [*B, n, 3], ubar [*B, n, 3], dist [*B, n, n + K])`` where ``dist`` holds the
        UAV-UAV then UAV-hazard centre distances at ``position``.

    Examples:
        >>> import torch
        >>> from torchrl_ctfde.envs import ScenarioConfig
        >>> from torchrl_ctfde.envs.planning import swarm_ifds_command
        >>> p = torch.tensor([[[0.0, 0.0, 2.0], [0.0, 5.0, 2.0]]])
        >>> cmd, ubar, _ = swarm_ifds_command(ScenarioConfig(), p, torch.zeros_like(p), p + 1.0,
        ...                                   torch.ones(1, 2, 3), torch.zeros(1, 0, 3), torch.zeros(1, 0, dtype=torch.bool))
        >>> (cmd - p).norm(dim=-1)  # free flight: V0 dt = 0.1 per step
        tensor([[0.1000, 0.1000]])
    """
    n = position.shape[-2]
    not_self = ~torch.eye(n, dtype=torch.bool, device=position.device)
    ubar, dist = obstacle_flow(
        cfg, position, goal, action,
        position.unsqueeze(-3), velocity.unsqueeze(-3), not_self,
        hazard_position.unsqueeze(-3), hazard_mask.unsqueeze(-2),
        local=local, hazard_radius=None if hazard_radius is None else hazard_radius.unsqueeze(-2),
    )
    if parked is not None:
        ubar = torch.where(parked.unsqueeze(-1), torch.zeros_like(ubar), ubar)
    return position + ubar * cfg.dt, ubar, dist


def obstacle_flow(
    cfg: ScenarioConfig,
    position: torch.Tensor,
    goal: torch.Tensor,
    action: torch.Tensor,
    uav_position: torch.Tensor,
    uav_velocity: torch.Tensor,
    uav_mask: torch.Tensor,
    hazard_position: torch.Tensor,
    hazard_mask: torch.Tensor,
    *,
    local: bool | torch.Tensor = True,
    hazard_radius: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """IFDS flow ``ubar`` of UAVs at ``position`` among given UAV and hazard obstacles.

    The obstacle rules of :func:`swarm_ifds_command` for any set of planning points: the UAVs
    ``uav_position`` (radius ``2 rho_u``, moving with ``uav_velocity``) that ``uav_mask`` admits,
    all of them (``local=False``) or those within ``d_nei`` (``local=True``), and the hazards within
    ``d_nei`` (radius ``rho_u + hazard_radius``, static), every radius grown by
    ``cfg.ifds_margin``. Used for the swarm's own step and for what-if steps (a UAV at a trial
    position among predicted neighbours).

    Args:
        cfg: scenario constants (``tangent_frame`` included).
        position, goal, action: ``[*S, 3]``.
        uav_position, uav_velocity: broadcastable to ``[*S, m, 3]``; uav_mask: to ``[*S, m]``.
        hazard_position: broadcastable to ``[*S, K, 3]``; hazard_mask: to ``[*S, K]``.
        local: bool, or a bool tensor broadcastable to ``[*S, 1]``.
        hazard_radius: broadcastable to ``[*S, K]``, default ``cfg.rho_o``.

    Returns:
        ``(ubar [*S, 3], dist [*S, m + K])``, the UAV then hazard centre distances.
    """
    rel_u = position.unsqueeze(-2) - uav_position
    rel_h = position.unsqueeze(-2) - hazard_position
    lead = torch.broadcast_shapes(rel_u.shape[:-2], rel_h.shape[:-2])
    rel = torch.cat([rel_u.expand(*lead, *rel_u.shape[-2:]), rel_h.expand(*lead, *rel_h.shape[-2:])], -2)
    dist = rel.norm(dim=-1)
    m = rel_u.shape[-2]
    uav_dist, hz_dist = dist[..., :m], dist[..., m:]
    if isinstance(local, bool):
        uav_link = uav_mask & (uav_dist < cfg.d_nei) if local else uav_mask.expand_as(uav_dist)
    else:
        uav_link = uav_mask & (~local | (uav_dist < cfg.d_nei))
    hz_link = hazard_mask & (hz_dist < cfg.d_nei)
    mask = torch.cat([uav_link, hz_link], -1)
    # neighbours move: (p_i - p_j) . v_j; hazards are static between redraws
    rel_v = torch.cat([(rel[..., :m, :] * uav_velocity).sum(-1), torch.zeros_like(hz_dist)], -1)
    k = hz_dist.shape[-1]
    if hazard_radius is None:
        radius = torch.cat([dist.new_full((m,), cfg.rho_ij), dist.new_full((k,), cfg.rho_ik)])
    else:
        hz_radius = (cfg.rho_u + hazard_radius.to(dist.dtype)).expand_as(hz_dist)
        radius = torch.cat([hz_radius.new_full((*hz_radius.shape[:-1], m), cfg.rho_ij), hz_radius], -1)
    if cfg.ifds_margin:
        radius = radius + cfg.ifds_margin
    r_goal = position - goal
    d_goal = r_goal.norm(dim=-1, keepdim=True)
    u = r_goal * (-cfg.v0 / d_goal.clamp(min=cfg.v0 * cfg.dt))
    ubar = ifds_flow(
        u, d_goal, action, rel, dist, radius, mask, rel_v,
        u_max=cfg.u_max, velocity_decay=cfg.velocity_decay, surface_floor=cfg.surface_floor,
        tangent_frame=cfg.tangent_frame,
    )
    return ubar, dist
