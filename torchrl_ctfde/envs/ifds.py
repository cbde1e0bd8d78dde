"""Batched interfered fluid dynamical system (IFDS), eq. (9)-(9.2) of the paper.

Notation follows the paper's section III-C. For a UAV at ``p`` with goal ``p_e`` and obstacles
``c`` (neighbour UAVs with ``rho_ic = 2 rho_u``, hazards with ``rho_ic = rho_u + rho_o``):

* initial flow ``u = -V0 (p - p_e) / max(||p - p_e||, r_arr)``. ``r_arr = V0 dt`` by default, so
  within one step of the goal the flow shrinks linearly and the step lands on the goal instead
  of oscillating around it (the unclamped flow is singular at the goal);
* ``Gamma_c = ||p - p_c||^2 / rho_ic^2``, ``n_c = dGamma/dp``;
* ``eta_c = exp(1 - 1/(||p - p_e|| (||p - p_c|| - rho_ic))) psi`` and ``tau_c`` likewise with
  ``theta`` (eq. 9.1), ``kappa = [cos phi, sin phi, 0]``;
* ``M_c u = u - n (n.u) / (Gamma^(1/eta) n.n) + t (n.u) / (Gamma^(1/tau) ||t|| ||n||)``, applied
  as vector operations with unit vectors, ``M_c u = u - g_n nh (nh.u) + g_t th (nh.u)``,
  ``g_n = Gamma^(-1/eta)``, ``g_t = Gamma^(-1/tau)``;
* the tangent ``t_c`` (``tangent_frame="obstacle"``, the default, as in the paper's reference IFDS
  of Wu et al. 2019 and the authors' code): ``kappa`` read in each obstacle's local frame
  ``(t1, t2, n)``. With ``g = p - p_c``, ``t1 = [g_y, -g_x, 0]`` (horizontal tangent),
  ``t2 = [g_x g_z, g_y g_z, -(g_x^2 + g_y^2)]`` (vertical tangent), both normalised, and
  ``t_c = cos(phi) t1 + sin(phi) t2``, a unit vector orthogonal to ``n``: ``phi`` picks, per
  obstacle, the side on which the UAV passes it. Straight above or below a centre
  (``g_x = g_y = 0``) ``t1`` and ``t2`` are undefined; the frame is then the limit reached from
  the obstacle's ``+x`` side, ``t1 = [0, -1, 0]``, ``t2 = [sign(g_z), 0, 0]``, so the UAV is still
  turned off the pole. ``tangent_frame="world"`` keeps the earlier reading, for ablations: ``t_c``
  is minus the world-frame ``kappa`` projected on the obstacle's tangent plane (zero when
  ``kappa`` is parallel to ``n``), so ``phi`` is one global direction of swirl;
* moving obstacles: ``ubar_c = M_c (u - v_c') + v_c'`` with ``v_c' = v_c exp(-Gamma_c/lambda)``;
* several obstacles are combined with the standard IFDS weights
  ``w_c = prod_{k != c} (Gamma_k - 1) / ((Gamma_k - 1) + (Gamma_c - 1))``, normalised to sum to
  one over the obstacles present, so that with no obstacle ``ubar = u`` (the paper's literal sum
  over obstacles would not move a UAV that has none);
* ``||ubar|| <= u_max``; next position ``p + ubar dt``.

Degenerate geometry stays finite: ``Gamma`` is clamped to ``>= 1``, so on and inside an obstacle
surface the whole normal component of the flow toward (and away from) the obstacle is removed and
the UAV slides along the surface instead of the formula diverging; the distances in eq. (9.1) are
floored at ``eps`` in magnitude (keeping their sign) and the exponent is clamped to
``[-exp_clip, exp_clip]``; coincident UAVs have no defined normal and exert no modulation on each
other (their contact is still a collision for the reward); a UAV at its goal has zero flow.
"""
from __future__ import annotations

import torch

from torchrl_ctfde.validation import check_choice

__all__ = ["TANGENT_FRAMES", "ifds_velocity", "ifds_flow"]

#: Frames in which the tangent direction ``kappa`` of eq. (9.1) can be read.
TANGENT_FRAMES = ("obstacle", "world")


def ifds_velocity(
    position: torch.Tensor,
    goal: torch.Tensor,
    action: torch.Tensor,
    obstacle_position: torch.Tensor,
    obstacle_radius: torch.Tensor,
    obstacle_mask: torch.Tensor,
    obstacle_velocity: torch.Tensor | None = None,
    *,
    v0: float = 1.0,
    arrival_radius: float = 0.1,
    eps: float = 1e-6,
    **flow_kwargs,
) -> torch.Tensor:
    """Disturbed flow ``ubar`` of every UAV, vectorised over any batch of UAVs and obstacles.

    Args:
        position: ``[*B, 3]`` UAV positions ``p``.
        goal: ``[*B, 3]`` goals ``p_e``.
        action: ``[*B, 3]`` actions ``(psi, theta, phi)``.
        obstacle_position: ``[*B, C, 3]`` obstacle centres ``p_c``.
        obstacle_radius: ``[*B, C]`` (or broadcastable) collision radii ``rho_ic``.
        obstacle_mask: ``[*B, C]`` bool, which obstacles act on the UAV (neighbours).
        obstacle_velocity: ``[*B, C, 3]`` obstacle velocities ``v_c``, or ``None`` (static).
        v0: speed of the initial flow.
        arrival_radius: distance to the goal under which the initial flow shrinks linearly.
        eps: floor of distances and of ``Gamma - 1`` in the weights.
        **flow_kwargs: the flow's constants, as :func:`ifds_flow` (``u_max``, ``velocity_decay``,
            ``surface_floor``, ``exp_clip``, ``tangent_frame``).

    Returns:
        ``[*B, 3]`` disturbed flow ``ubar``; ``position + ubar * dt`` is the next position.

    Examples:
        >>> import torch
        >>> from torchrl_ctfde.envs.ifds import ifds_velocity
        >>> p = torch.zeros(1, 3); goal = torch.tensor([[5.0, 0.0, 0.0]])
        >>> a = torch.tensor([[1.0, 1.0, 1.57]])
        >>> obs = torch.tensor([[[1.0, 0.0, 0.0]]])  # a hazard straight ahead
        >>> u = ifds_velocity(p, goal, a, obs, torch.full((1, 1), 0.7), torch.ones(1, 1, dtype=torch.bool))
        >>> bool(u[0, 0] < 1.0) and bool(u.norm() > 0)  # slowed down and deflected
        True
    """
    r_goal = position - goal
    d_goal = r_goal.norm(dim=-1, keepdim=True)
    u = -v0 * r_goal / d_goal.clamp(min=max(arrival_radius, eps))
    rel = position.unsqueeze(-2) - obstacle_position  # [*B, C, 3]
    dist = rel.norm(dim=-1)
    rel_v = None if obstacle_velocity is None else (rel * obstacle_velocity).sum(-1)
    return ifds_flow(u, d_goal, action, rel, dist, obstacle_radius, obstacle_mask, rel_v, eps=eps, **flow_kwargs)


def ifds_flow(
    u: torch.Tensor,
    d_goal: torch.Tensor,
    action: torch.Tensor,
    rel: torch.Tensor,
    dist: torch.Tensor,
    obstacle_radius: torch.Tensor,
    obstacle_mask: torch.Tensor,
    rel_v: torch.Tensor | None = None,
    *,
    u_max: float = 5.0,
    velocity_decay: float = 8.0,
    surface_floor: float = 0.0,
    eps: float = 1e-6,
    exp_clip: float = 30.0,
    tangent_frame: str = "obstacle",
) -> torch.Tensor:
    """The kernel of :func:`ifds_velocity` on precomputed geometry (what the env already has).

    Args:
        u: ``[*B, 3]`` initial flow; ``d_goal``: ``[*B, 1]`` distance to the goal.
        action: ``[*B, 3]``; ``rel``: ``[*B, C, 3]`` = ``p - p_c``; ``dist``: ``[*B, C]`` = ``||rel||``.
        obstacle_radius, obstacle_mask: as in :func:`ifds_velocity`.
        rel_v: ``[*B, C]`` = ``(p - p_c) . v_c`` for moving obstacles, or ``None``.
        u_max: bound on ``||ubar||``.
        velocity_decay: ``lambda`` in ``exp(-Gamma/lambda)``.
        surface_floor: floor of the surface distance ``||p - p_c|| - rho_ic`` in eq. (9.1) for
            UAVs outside the obstacle (``0`` is the paper's formula).
        eps: floor of distances and of ``Gamma - 1`` in the weights.
        exp_clip: bound on the exponent of eq. (9.1).
        tangent_frame: ``"obstacle"`` (default: ``kappa`` in each obstacle's frame) or
            ``"world"`` (the ablation), see the module docstring.

    Both frames are computed without building a 3x3 matrix per obstacle: with unit normals
    ``nh_c`` and normalised weights ``w_c``,
    ``ubar = u + sum_c w_c (nh_c . (u - v_c')) (g_t th_c - g_n nh_c)``. In the obstacle frame
    ``th_c = cos(phi) t1_c + sin(phi) t2_c`` is written with the normal's azimuth
    ``(c_x, c_y) = (nh_x, nh_y) / h`` and ``h = ||(nh_x, nh_y)||``, so the sum reduces to five
    weighted sums over the obstacles combined with ``cos(phi)``, ``sin(phi)``; in the world frame
    ``th_c = (s_c nh_c - kappa) / ||s_c nh_c - kappa||`` with ``s_c = nh_c . kappa`` reduces to one
    weighted sum of the normals and one multiple of ``kappa``. Nothing of size ``C x 3`` but the
    normals is materialised.
    """
    if tangent_frame not in TANGENT_FRAMES:  # the message only off the hot path
        check_choice("tangent_frame", tangent_frame, TANGENT_FRAMES)
    psi, theta, phi = action.unbind(-1)
    inv_d = 1.0 / dist.clamp(min=eps)
    nh = rel * inv_d.unsqueeze(-1)  # unit normal (shorter than 1 only for coincident centres)
    radius = obstacle_radius.expand_as(dist)
    gamma_c = (dist / radius).square().clamp(min=1.0)

    # eq. (9.1): eta = exp(1 - 1 / (d_goal (d_c - rho))) psi, same shape factor for tau.
    surface = dist - radius
    surface = torch.where(surface >= 0, surface.clamp(min=max(surface_floor, eps)), surface.clamp(max=-eps))
    shape = (1.0 - 1.0 / (surface * d_goal.clamp(min=eps))).clamp(-exp_clip, exp_clip).exp()
    log_gamma = gamma_c.log()
    g_n = torch.exp(-log_gamma / (shape * psi.unsqueeze(-1)).clamp(min=1e-30))  # Gamma^(-1/eta) in (0, 1]
    g_t = torch.exp(-log_gamma / (shape * theta.unsqueeze(-1)).clamp(min=1e-30))

    nu = (nh @ u.unsqueeze(-1)).squeeze(-1)  # nh . u
    if rel_v is not None:
        nu = nu - torch.exp(-gamma_c / velocity_decay) * rel_v * inv_d

    # standard IFDS weights w_c = prod_{k != c} g_k / (g_k + g_c), g = Gamma - 1; absent k -> factor 1.
    # The k = c factor (1/2 for every c) cancels in the normalisation, so it is not removed.
    g = (gamma_c - 1.0).clamp(min=eps)
    g_k = torch.where(obstacle_mask, g, torch.full_like(g, 1e30)).unsqueeze(-2)
    w = (g_k / (g_k + g.unsqueeze(-1))).prod(-1) * obstacle_mask
    w = w / w.sum(-1, keepdim=True).clamp(min=1e-30)  # all zero when no obstacle acts: ubar = u

    coef = w * nu
    cos_phi, sin_phi = phi.cos().unsqueeze(-1), phi.sin().unsqueeze(-1)  # [*B, 1]
    if tangent_frame == "obstacle":
        n_x, n_y, n_z = nh.unbind(-1)
        h = torch.sqrt(n_x.square() + n_y.square())
        pole = h <= 1e-6  # straight above / below the centre: the limit from the +x side
        inv_h = 1.0 / h.clamp(min=1e-6)
        c_x = torch.where(pole, torch.ones_like(h), n_x * inv_h)
        c_y = torch.where(pole, torch.zeros_like(h), n_y * inv_h)
        a = coef * g_t
        # sum_c a_c th_c, th = cos(phi) [c_y, -c_x, 0] + sin(phi) [c_x n_z, c_y n_z, -h]
        sa_x, sa_y = (a * c_x).sum(-1, keepdim=True), (a * c_y).sum(-1, keepdim=True)
        az = a * n_z
        sa_xz, sa_yz = (az * c_x).sum(-1, keepdim=True), (az * c_y).sum(-1, keepdim=True)
        sa_h = (a * h).sum(-1, keepdim=True)
        tangential = torch.cat(
            [cos_phi * sa_y + sin_phi * sa_xz, sin_phi * sa_yz - cos_phi * sa_x, -sin_phi * sa_h], -1
        )
        ubar = u + tangential - ((coef * g_n).unsqueeze(-2) @ nh).squeeze(-2)
    else:
        kappa = torch.cat([cos_phi, sin_phi, torch.zeros_like(cos_phi)], -1)  # [*B, 3]
        s = (nh @ kappa.unsqueeze(-1)).squeeze(-1)  # nh . kappa
        t_sq = 1.0 - s.square() * (2.0 - (dist * inv_d).square())  # ||s nh - kappa||^2
        inv_t = t_sq.clamp(min=eps * eps).rsqrt()
        alpha = coef * (g_t * s * inv_t - g_n)
        beta = (coef * g_t * inv_t).sum(-1, keepdim=True)
        ubar = u + (alpha.unsqueeze(-2) @ nh).squeeze(-2) - beta * kappa
    speed = ubar.norm(dim=-1, keepdim=True)
    return ubar * (u_max / speed.clamp(min=u_max))
