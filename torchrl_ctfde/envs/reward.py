"""Per-agent path reward ``r_path = r_int + r_avo + r_con`` (eq. 10, 11, 13, 15, 10.1) and contacts."""
from __future__ import annotations

import torch

from torchrl_ctfde.envs.scenario import ScenarioConfig

__all__ = ["threat_penalty", "path_reward"]


def threat_penalty(
    dist: torch.Tensor, rho: float, d_thr: float, r_a: float, mask: torch.Tensor, r_in: float = 0.0
) -> torch.Tensor:
    """Sum over obstacles of eq. (10)/(11): ``(d - (rho + d_thr)) / rho - r_a`` inside the threat zone,
    plus, in contact (``d < rho``), the authors' in-obstacle term ``(d - rho) / rho - r_in``.

    Args:
        dist: ``[..., C]`` centre distances to the obstacles.
        rho: collision radius ``rho_ik`` (hazards) or ``rho_ij`` (UAVs).
        d_thr: threat distance.
        r_a: threat constant.
        mask: ``[..., C]`` bool, obstacles that count (present, not self).
        r_in: in-contact constant (``0`` and no contact term when ``r_in`` is ``0``).

    Returns:
        ``[...]`` the (non-positive) avoidance reward.
    """
    threat = mask & (dist < rho + d_thr)
    value = torch.where(threat, (dist - (rho + d_thr)) / rho - r_a, torch.zeros_like(dist))
    if r_in:
        contact = mask & (dist < rho)
        value = value + torch.where(contact, (dist - rho) / rho - r_in, torch.zeros_like(dist))
    return value.sum(-1)


def path_reward(
    cfg: ScenarioConfig,
    position: torch.Tensor,
    start: torch.Tensor,
    goal: torch.Tensor,
    hazard_dist: torch.Tensor,
    hazard_mask: torch.Tensor,
    uav_dist: torch.Tensor,
    uav_mask: torch.Tensor,
    segment: torch.Tensor,
    path_length: torch.Tensor,
    arrived: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Reward of every UAV after a step.

    Args:
        cfg: scenario constants.
        position: ``[*B, 3]`` new positions.
        start, goal: ``[*B, 3]``.
        hazard_dist, hazard_mask: ``[*B, K]`` distances to the hazards and which are present.
        uav_dist, uav_mask: ``[*B, I]`` distances to the other UAVs and which count (not self).
        segment: ``[*B]`` length of the segment just flown ``Le_t`` (eq. 3).
        path_length: ``[*B]`` total path length so far, this segment included (eq. 5).
        arrived: ``[*B]`` bool, UAVs that had reached their target area before this step: they
            are parked and get zero reward; the bonus ``r_b`` is paid on the arrival step only.

    Returns:
        ``(reward [*B], reached [*B] bool, violation [*B] bool)``; ``reached`` is latched
        (``arrived`` or within ``d_com`` now).
    """
    d_goal = (position - goal).norm(dim=-1)
    d0 = (start - goal).norm(dim=-1).clamp(min=1e-6)
    if arrived is None:
        arrived = torch.zeros_like(d_goal, dtype=torch.bool)
    reached = (d_goal < cfg.d_com) | arrived
    r_int = -d_goal / d0 + cfg.r_b * reached
    r_avo = threat_penalty(hazard_dist, cfg.rho_ik, cfg.d_thr, cfg.r_a, hazard_mask, cfg.r_in) + threat_penalty(
        uav_dist, cfg.rho_ij, cfg.d_thr, cfg.r_a, uav_mask, cfg.r_in
    )
    z = position[..., 2]
    violation = (
        ((segment < cfg.le_min) & ~reached) | (z < cfg.h_min) | (z > cfg.h_max) | (path_length > cfg.le_total)
    )
    r_con = -cfg.r_c * violation
    reward = torch.where(arrived, torch.zeros_like(d_goal), r_int + r_avo + r_con)
    return reward, reached, violation & ~arrived
