"""The lookahead's imagined rollouts, fused: all envs, UAVs and candidates in one sparse batch per step.

:func:`lookahead_scores` gives the numbers that stepping the env's own
:func:`~torchrl_ctfde.envs.planning.obstacle_flow` and :func:`~torchrl_ctfde.envs.reward.path_reward`
over ``[*B, n, A, ...]`` candidate tensors gives, up to float rounding
(``test/test_lookahead_speed.py`` flies both). Rounding differs in the last bits (sums in
another order), so an imagined distance that lands within rounding of a threshold (a threat-zone
edge, ``d_nei``, ``d_com``) can fall on the other side of it, and that candidate's score then
differs by the term's jump (``r_a = 0.3`` at a threat-zone edge): one candidate of the 83,000 of
``benchmarks/lookahead_speed.py``'s two U24 decisions, none of its U6 and U12 ones or the tests'.
It does less work because most (UAV, obstacle) pairs are out of reach:

* per imagined step, the obstacles (the ``n`` UAVs at their predicted positions, then the ``K``
  hazard slots) near the box around each UAV's ``A`` imagined points are found first, and
  squared distances are computed only for those; the pairs within reach of the flow (``d_nei``,
  or every other UAV in CTPDE) or of a threat zone are kept;
* the IFDS modulation (eq. 9-9.2) and the threat and contact terms (eq. 10-11) run on the kept
  pairs only, laid out per axis (no ``[..., 3]`` reductions, no ``expand`` of candidate
  tensors), and are summed back to their rows with one ``index_add_``;
* the distances after step ``h`` are the obstacle geometry of step ``h + 1`` (the other UAVs at
  ``t + h + 1``, the same hazards), so each step finds the pairs once for the reward and the next
  flow;
* the IFDS weights come from a ``[slots, rows]`` table of each row's acting obstacles (``slots``:
  the most obstacles near one UAV), not an ``[n + K, n + K]`` product per row;
* parked UAVs get no pairs at all (they stay put and score 0); per-column constants and the
  start-goal distances are built once per call.
"""
from __future__ import annotations

import functools
import math
from typing import NamedTuple

import torch

from torchrl_ctfde.envs.planning import obstacle_flow
from torchrl_ctfde.envs.reward import path_reward
from torchrl_ctfde.envs.scenario import ScenarioConfig

__all__ = ["barrier_choice", "barrier_slack", "dense_rollout", "lookahead_scores", "rollout_scores", "slack_choice"]

_EPS = 1e-6  # ifds_flow's floor of distances and of Gamma - 1
_EXP_CLIP = 30.0  # ifds_flow's bound on the exponent of eq. (9.1)
_SLACK = 1.0 + 1e-4  # squared radii of the pre-selection, grown past float rounding of the distances


class _Pairs(NamedTuple):
    """(row, obstacle) pairs: flat row (env, UAV, candidate), obstacle column ``[0, n + K)``, flat
    ``env * (n + K) + column``, slot (distinct among a row's pairs, ``< slots``), ``p - p_c`` per
    axis and the distance ``||p - p_c||``."""

    row: torch.Tensor
    col: torch.Tensor
    env_col: torch.Tensor
    slot: torch.Tensor
    slots: int
    rel: list
    dist: torch.Tensor


def lookahead_scores(
    cfg: ScenarioConfig,
    position: torch.Tensor,
    velocity: torch.Tensor,
    start: torch.Tensor,
    goal: torch.Tensor,
    path_length: torch.Tensor,
    reached: torch.Tensor,
    hazard_position: torch.Tensor,
    hazard_mask: torch.Tensor,
    hazard_radius: torch.Tensor,
    actions: torch.Tensor,
    horizon: int,
    gamma: float,
    local: bool,
    separation: bool = False,
    active: torch.Tensor | None = None,
) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
    """Discounted imagined return of every candidate action of every UAV, plus the terminal cost.

    The rollout of :class:`~torchrl_ctfde.planners.LookaheadIFDSPolicy`: each UAV flies
    ``horizon`` steps of its own IFDS flow with the candidate held, the other UAVs move on at
    their current velocity, the hazards stay; the score is the env's reward of each step,
    discounted by ``gamma``, plus ``-d^2 / (2 d_0 V_0 dt)`` for a UAV that has not arrived.

    Args:
        cfg: scenario constants (``tangent_frame`` and ``ifds_margin`` included).
        position, velocity, start, goal: ``[*B, n, 3]``.
        path_length: ``[*B, n]`` path flown so far; reached: ``[*B, n]`` bool, parked UAVs.
        hazard_position: ``[*B, K, 3]``; hazard_mask: ``[*B, K]`` bool; hazard_radius: ``[*B, K]``
            (the flow's obstacle radius is ``rho_u + hazard_radius``; the reward keeps
            ``rho_ik``, as the env's).
        actions: ``[A, 3]`` candidates.
        horizon: imagined steps ``H``.
        gamma: discount of the imagined rewards.
        local: ``True`` (CTFDE): only the UAVs within ``d_nei`` bend the flow; ``False`` (CTPDE):
            every other UAV does. Hazards act within ``d_nei`` in both.
        separation: also return each candidate's predicted clearances, now (``h = 0``) and after
            every imagined step ``h = 1 .. H``: to the nearest moving UAV (centre distance minus
            ``rho_ij``) and to the nearest static obstacle (a parked UAV, minus ``rho_ij``, or a
            present hazard, minus ``rho_ik``: the env's contact distances), at their predicted
            positions, each capped at ``d_nei - max(rho_ij, rho_ik)`` (the cap for a UAV parked now).
        active: ``None`` (every UAV) or ``[*B, n]`` bool, the UAVs whose candidates are rolled out
            among all the others: the rows of the other UAVs get no obstacle pairs (the bulk of the
            work), so their scores and clearances are those of free flight and mean nothing.

    Returns:
        ``[*B, n, A]`` scores, and with ``separation`` the ``[*B, n, A, H + 1, 2]`` clearances.

    Examples:
        >>> import torch
        >>> from torchrl_ctfde.envs import ScenarioConfig
        >>> from torchrl_ctfde.planners.lookahead_kernels import lookahead_scores
        >>> p = torch.tensor([[[0.0, 0.0, 2.0]]]); goal = torch.tensor([[[5.0, 0.0, 2.0]]])
        >>> none = torch.zeros(1, 0, 3)
        >>> s = lookahead_scores(ScenarioConfig(), p, torch.zeros_like(p), p, goal, torch.zeros(1, 1),
        ...                      torch.zeros(1, 1, dtype=torch.bool), none, torch.zeros(1, 0, dtype=torch.bool),
        ...                      torch.zeros(1, 0), torch.ones(2, 3), horizon=3, gamma=1.0, local=True)
        >>> s.shape, bool(s[0, 0, 0] == s[0, 0, 1])  # alone in free space, every action flies the same
        (torch.Size([1, 1, 2]), True)
    """
    lead, n, A, K = position.shape[:-2], position.shape[-2], actions.shape[0], hazard_position.shape[-2]
    E, C = math.prod(lead), n + K
    rows, dev, dtype = E * n * A, position.device, position.dtype
    p, v = position.reshape(E, n, 3), velocity.reshape(E, n, 3).to(dtype)
    hz = hazard_position.reshape(E, K, 3).to(dtype)
    actions = actions.to(device=dev, dtype=dtype)
    full = functools.partial(torch.full, device=dev, dtype=dtype)
    one = full((), 1.0)

    # per (env, column) constants, flat: a pair's column data is one gather away
    margin = cfg.ifds_margin
    flow_radius = torch.cat([full((E, n), cfg.rho_ij + margin),
                             cfg.rho_u + margin + hazard_radius.reshape(E, K).to(dtype)], -1).reshape(-1)
    column_velocity = [c.contiguous() for c in torch.cat([v, v.new_zeros(E, K, 3)], 1).reshape(-1, 3).unbind(-1)]
    reward_rho = torch.tensor([cfg.rho_ij] * n + [cfg.rho_ik] * K, device=dev, dtype=dtype)
    # a pair acts on the flow while nearer than reach (every other UAV in CTPDE, else d_nei)
    reach = torch.tensor([cfg.d_nei if local else math.inf] * n + [cfg.d_nei] * K, device=dev, dtype=dtype)
    # UAV i's obstacles: the other UAVs and the present hazards; a pair is kept if it is near enough
    # to act on the flow or to enter the reward (a threat zone), and none of a parked UAV is (it
    # stays put and scores 0 whatever it senses)
    counted = torch.cat([~torch.eye(n, dtype=torch.bool, device=dev).expand(E, n, n),
                         hazard_mask.reshape(E, 1, K).expand(E, n, K)], -1)
    counted = counted & ~reached.reshape(E, n, 1)
    if active is not None:
        counted = counted & active.reshape(E, n, 1)
    keep_sq = torch.maximum(reach, reward_rho + cfg.d_thr).square() * _SLACK
    keep_sq = torch.where(counted, keep_sq, full((), -1.0))  # [E, n, C]

    # per-row action constants (rows are env x UAV x candidate, the candidate fastest)
    psi, theta, phi = actions.unbind(-1)
    neg_inv_psi, neg_inv_theta = (-1.0 / psi).repeat(E * n), (-1.0 / theta).repeat(E * n)
    cos_phi, sin_phi = phi.cos().repeat(E * n), phi.sin().repeat(E * n)

    def pairs(q: list[torch.Tensor], h: int) -> _Pairs:
        """The kept (row, obstacle) pairs of the points ``q`` (x, y, z ``[E, n, A]``) at step ``h``."""
        obstacles = torch.cat([p + v * (h * cfg.dt), hz], 1).unbind(-1)  # [E, C] per axis
        # an obstacle is a candidate of UAV i if it is near the box around i's A points (the box is
        # never farther than a point, in floats too: rounding is monotone)
        gap2 = None
        for qc, oc in zip(q, obstacles):  # the three axes
            low, high = torch.aminmax(qc, dim=-1)
            oc = oc.unsqueeze(1)
            gap = (low.unsqueeze(-1) - oc).clamp(min=0) + (oc - high.unsqueeze(-1)).clamp(min=0)
            gap2 = gap * gap if gap2 is None else torch.addcmul(gap2, gap, gap)
        near = (gap2 < keep_sq).view(-1).nonzero().squeeze(-1)  # (UAV, obstacle) in [E * n * C]
        uav = near // C
        col = near - uav * C
        env_col = (uav // n) * C + col
        count = torch.bincount(uav, minlength=E * n)
        slot = torch.arange(near.numel(), device=dev) - (count.cumsum(0) - count).index_select(0, uav)
        slots = int(count.max()) if count.numel() else 0
        rel = [qc.view(E * n, A).index_select(0, uav) - oc.reshape(-1).index_select(0, env_col).unsqueeze(-1)
               for qc, oc in zip(q, obstacles)]  # [near, A] per axis
        d2 = torch.addcmul(torch.addcmul(rel[0] * rel[0], rel[1], rel[1]), rel[2], rel[2])
        kept = (d2 < keep_sq.view(-1).index_select(0, near).unsqueeze(-1)).view(-1).nonzero().squeeze(-1)
        t = kept // A
        row = uav.index_select(0, t) * A + (kept - t * A)
        return _Pairs(
            row, col.index_select(0, t), env_col.index_select(0, t), slot.index_select(0, t), slots,
            [x.view(-1).index_select(0, kept) for x in rel], d2.view(-1).index_select(0, kept).sqrt(),
        )

    def avoidance(kept: _Pairs) -> torch.Tensor:
        """``r_avo [rows]``: eq. (10)-(11) and the in-contact term of every pair, summed per row."""
        row, dist = kept.row, kept.dist
        rho = reward_rho.index_select(0, kept.col)
        edge = rho + cfg.d_thr
        value = torch.where(dist < edge, (dist - edge) / rho - cfg.r_a, torch.zeros_like(dist))
        if cfg.r_in:
            value = value + torch.where(dist < rho, (dist - rho) / rho - cfg.r_in, torch.zeros_like(dist))
        return torch.zeros(rows, device=dev, dtype=dtype).index_add_(0, row, value)

    def flow(kept: _Pairs, u: list[torch.Tensor], d_goal: torch.Tensor) -> list[torch.Tensor]:
        """IFDS flow (x, y, z ``[rows]``): ``ifds_flow`` on the acting pairs, summed per row."""
        row, env_col, dist = kept.row, kept.env_col, kept.dist
        rx, ry, rz = kept.rel
        ux, uy, uz = u
        inside = dist < reach.index_select(0, kept.col)
        inv_d = 1.0 / dist.clamp(min=_EPS)
        n_x, n_y, n_z = rx * inv_d, ry * inv_d, rz * inv_d
        radius = flow_radius.index_select(0, env_col)
        gamma_c = (dist / radius).square().clamp(min=1.0)
        surface = dist - radius
        surface = torch.where(surface >= 0, surface.clamp(min=max(cfg.surface_floor, _EPS)), surface.clamp(max=-_EPS))
        dg = d_goal.clamp(min=_EPS).index_select(0, row)
        # eq. (9.1): Gamma^(-1/eta) with eta = shape psi; shape >= exp(-30), so ifds_flow's floor of
        # eta at 1e-30 never binds
        decay = gamma_c.log() / (1.0 - 1.0 / (surface * dg)).clamp(-_EXP_CLIP, _EXP_CLIP).exp()
        g_n = torch.exp(decay * neg_inv_psi.index_select(0, row))
        g_t = torch.exp(decay * neg_inv_theta.index_select(0, row))
        vx, vy, vz = (c.index_select(0, env_col) for c in column_velocity)
        ru = torch.addcmul(torch.addcmul(rx * ux.index_select(0, row), ry, uy.index_select(0, row)),
                           rz, uz.index_select(0, row))
        rv = torch.addcmul(torch.addcmul(rx * vx, ry, vy), rz, vz)
        nu = (ru - torch.exp(-gamma_c / cfg.velocity_decay) * rv) * inv_d
        # IFDS weights w_c = prod_k g_k / (g_k + g_c) = 1 / prod_k (1 + g_c / g_k) over the acting
        # obstacles k of the row, from a [slots, rows] table of each row's 1 / g (0: no obstacle)
        g = (gamma_c - 1.0).clamp(min=_EPS)
        inv_g = torch.where(inside, 1.0 / g, torch.zeros_like(g))
        table = torch.zeros(kept.slots * rows, device=dev, dtype=dtype)
        table = table.index_put_((kept.slot * rows + row,), inv_g).view(kept.slots, rows)
        w = inside / torch.addcmul(one, table.index_select(1, row), g).prod(0)
        coef = w * nu  # the row's sum of w normalises below, where ifds_flow normalises w first
        cos_p, sin_p = cos_phi.index_select(0, row), sin_phi.index_select(0, row)
        if cfg.tangent_frame == "obstacle":
            h_xy = torch.sqrt(n_x * n_x + n_y * n_y)
            pole = h_xy <= 1e-6  # straight above / below the centre: the limit from the +x side
            inv_h = 1.0 / h_xy.clamp(min=1e-6)
            c_x = torch.where(pole, torch.ones_like(h_xy), n_x * inv_h)
            c_y = torch.where(pole, torch.zeros_like(h_xy), n_y * inv_h)
            a, cn = coef * g_t, coef * g_n
            a_cos, a_sin = a * cos_p, a * sin_p * n_z
            # a th - cn nh with th = cos(phi) [c_y, -c_x, 0] + sin(phi) [c_x n_z, c_y n_z, -h]
            terms = torch.stack([
                w,
                torch.addcmul(a_cos * c_y, a_sin, c_x) - cn * n_x,
                torch.addcmul(-a_cos * c_x, a_sin, c_y) - cn * n_y,
                -(a * sin_p * h_xy + cn * n_z),
            ])
        else:
            s = n_x * cos_p + n_y * sin_p  # nh . kappa
            t_sq = 1.0 - s.square() * (2.0 - (dist * inv_d).square())
            inv_t = t_sq.clamp(min=_EPS * _EPS).rsqrt()
            alpha = coef * (g_t * s * inv_t - g_n)
            beta = coef * g_t * inv_t
            terms = torch.stack([w, alpha * n_x - beta * cos_p, alpha * n_y - beta * sin_p, alpha * n_z])
        sums = torch.zeros(4, rows, device=dev, dtype=dtype).index_add_(1, row, terms)
        norm = 1.0 / sums[0].clamp(min=1e-30)  # rows with no obstacle: sums are 0 and ubar = u
        ubar = [uc + sc * norm for uc, sc in zip(u, sums[1:])]
        speed = torch.sqrt(ubar[0] * ubar[0] + ubar[1] * ubar[1] + ubar[2] * ubar[2])
        scale = cfg.u_max / speed.clamp(min=cfg.u_max)
        return [uc * scale for uc in ubar]

    def norm3(x, y, z):
        return torch.sqrt(torch.addcmul(torch.addcmul(x * x, y, y), z, z))

    q = [c.reshape(E, n, 1).expand(E, n, A).contiguous() for c in p.unbind(-1)]
    goal_c = goal.reshape(E, n, 1, 3).to(dtype).unbind(-1)
    path = path_length.reshape(E, n, 1).to(dtype).expand(E, n, A)
    arrived = reached.reshape(E, n, 1).expand(E, n, A)
    d0 = norm3(*(s - g for s, g in zip(start.reshape(E, n, 1, 3).to(dtype).unbind(-1), goal_c))).clamp(min=1e-6)
    r_goal = [qc - gc for qc, gc in zip(q, goal_c)]
    d_goal = norm3(*r_goal)
    parked_column = torch.cat([reached.reshape(E, n), reached.new_zeros(E, K)], -1).reshape(-1)
    cap = cfg.d_nei - max(cfg.rho_ij, cfg.rho_ik)  # every obstacle nearer than that is kept (keep_sq >= d_nei^2)

    def nearest_clearance(kept: _Pairs) -> torch.Tensor:
        """``[E, n, A, 2]``: the clearance to the nearest moving UAV and to the nearest static obstacle."""
        clear = kept.dist - reward_rho.index_select(0, kept.col)
        moving = (kept.col < n) & ~parked_column.index_select(0, kept.env_col)
        out = [full((rows,), cap).scatter_reduce_(0, kept.row[which], clear[which], "amin") for which in (moving, ~moving)]
        return torch.stack(out, -1).view(E, n, A, 2)

    geometry = pairs(q, 0)
    score = torch.zeros(E, n, A, device=dev, dtype=dtype)
    nearest = [nearest_clearance(geometry)] if separation else []
    discount = 1.0
    for h in range(horizon):
        pull = -cfg.v0 / d_goal.clamp(min=cfg.v0 * cfg.dt)
        u = [(rc * pull).view(-1) for rc in r_goal]
        ubar = flow(geometry, u, d_goal.view(-1))
        moving = (~arrived).to(dtype)
        new_q = [qc + (uc.view(E, n, A) * moving) * cfg.dt for qc, uc in zip(q, ubar)]
        segment = norm3(*(nc - qc for nc, qc in zip(new_q, q)))
        path = path + segment
        geometry = pairs(new_q, h + 1)  # the reward's distances now, the flow's obstacles next step
        r_goal = [qc - gc for qc, gc in zip(new_q, goal_c)]
        d_goal = norm3(*r_goal)
        now = (d_goal < cfg.d_com) | arrived
        z = new_q[2]
        violation = ((segment < cfg.le_min) & ~now) | (z < cfg.h_min) | (z > cfg.h_max) | (path > cfg.le_total)
        r_avo = avoidance(geometry).view(E, n, A)
        if separation:
            nearest.append(nearest_clearance(geometry))
        reward = -d_goal / d0 + cfg.r_b * now + r_avo - cfg.r_c * violation
        score = score + discount * torch.where(arrived, torch.zeros_like(reward), reward)
        discount *= gamma
        arrived, q = now, new_q
    terminal = -d_goal.square() / (2 * d0 * cfg.v0 * cfg.dt)
    score = score + discount * torch.where(arrived, torch.zeros_like(terminal), terminal)
    if separation:
        return score.reshape(*lead, n, A), torch.stack(nearest, -2).reshape(*lead, n, A, horizon + 1, 2)
    return score.reshape(*lead, n, A)


@torch.no_grad()
def rollout_scores(
    policy, td, separation: bool = False, rollout=None, actions: torch.Tensor | None = None
) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
    """``[*B, n, A]``: :func:`lookahead_scores` rolled out with the env's own flow and reward, per imagined step.

    The readable reference of the fused kernel (and the lookahead as it was before it): every
    candidate of every UAV flies ``policy.horizon`` steps of
    :func:`~torchrl_ctfde.envs.planning.obstacle_flow` over all obstacles, scored by
    :func:`~torchrl_ctfde.envs.reward.path_reward` (:func:`dense_rollout`); eagerly several times
    slower, the same numbers up to float rounding (a distance within rounding of a threshold can
    land on its other side).

    Args:
        policy: a :class:`~torchrl_ctfde.planners.LookaheadIFDSPolicy` (its scenario, mode,
            candidates, horizon and discount).
        td: what the policy reads.
        separation: also return :func:`lookahead_scores`' ``[*B, n, A, H + 1, 2]`` clearances,
            from every candidate's distances to all other UAVs and hazards.
        rollout: :func:`dense_rollout` (default) or a compiled form of it.
        actions: ``[A, 3]`` the candidates to score; default ``policy.actions``.
    """
    get = td.get
    return (rollout or dense_rollout)(
        policy.scenario, policy.mode == "ctfde", policy.horizon, policy.gamma, separation,
        policy.actions if actions is None else actions,
        *(get(("agents", k)) for k in ("position", "velocity", "start", "goal")),
        *(get(("agents", "info", k))[..., 0] for k in ("path_length", "reached")),
        get(("hazards", "position")), *(get(("hazards", k))[..., 0] for k in ("mask", "radius")),
    )


def dense_rollout(cfg: ScenarioConfig, local: bool, horizon: int, gamma: float, separation: bool, actions, p, v,
                  start, goal, path, arrived, hazard_position, hazard_mask, hazard_radius):
    """The imagined rollouts of :func:`rollout_scores` on dense ``[*B, n, A, n + K]`` tensors.

    A function of tensors and constants only, so ``torch.compile`` can fuse a whole decision of
    one swarm shape into a few kernels (``LookaheadIFDSPolicy(compile=True)``); the arguments are
    :func:`lookahead_scores`' (``local`` its ``local``, ``separation`` its ``separation``), the
    candidates ``actions`` ``[A, 3]``.
    """
    A, n, d = actions.shape[0], p.shape[-2], p.dim() - 1
    hz = hazard_position[..., None, None, :, :]  # [*B, 1, 1, K, 3]: against every UAV and candidate
    hz_in, hz_r = hazard_mask[..., None, None, :], hazard_radius[..., None, None, :]
    parked_uav = arrived[..., None, None, :]  # [*B, 1, 1, n]

    def per_action(x):  # [*B, n, ...] -> [*B, n, A, ...]
        return x.unsqueeze(d).expand(*x.shape[:d], A, *x.shape[d:])

    q, start, goal, path, arrived = map(per_action, (p, start, goal, path, arrived))
    action = actions.to(p.device).expand(*q.shape[:-1], 3)
    uav_mask = ~torch.eye(n, dtype=torch.bool, device=p.device).unsqueeze(-2)
    hz_present = hz_in.expand(*q.shape[:-1], hz.shape[-2])
    score, discount = torch.zeros(q.shape[:-1], device=p.device), 1.0
    parked_now = arrived.clone()
    cap = cfg.d_nei - max(cfg.rho_ij, cfg.rho_ik)

    def nearest(at, uav_dist):  # [*B, n, A, 2]: clearance to the nearest moving UAV and static obstacle, capped
        clear = uav_dist - cfg.rho_ij
        hazard = ((at.unsqueeze(-2) - hz).norm(dim=-1) - cfg.rho_ik).masked_fill(~hz_present, math.inf)
        hazard = hazard.amin(-1) if hazard.shape[-1] else hazard.new_full(hazard.shape[:-1], math.inf)  # no slot
        near = torch.stack([clear.masked_fill(~uav_mask | parked_uav, math.inf).amin(-1),
                            torch.minimum(clear.masked_fill(~uav_mask | ~parked_uav, math.inf).amin(-1), hazard)], -1)
        return torch.where(parked_now.unsqueeze(-1), torch.full_like(near, cap), near.clamp(max=cap))

    nearest_uav = [nearest(q, (q.unsqueeze(-2) - p[..., None, None, :, :]).norm(dim=-1))] if separation else []
    for h in range(horizon):
        others = (p + v * (h * cfg.dt))[..., None, None, :, :]
        ubar, _ = obstacle_flow(cfg, q, goal, action, others, v[..., None, None, :, :], uav_mask, hz, hz_in,
                                local=local, hazard_radius=hz_r)
        new_q = q + torch.where(arrived.unsqueeze(-1), torch.zeros_like(ubar), ubar) * cfg.dt
        segment = (new_q - q).norm(dim=-1)
        path = path + segment
        uav_dist = (new_q.unsqueeze(-2) - (p + v * ((h + 1) * cfg.dt))[..., None, None, :, :]).norm(dim=-1)
        reward, arrived, _ = path_reward(cfg, new_q, start, goal, (new_q.unsqueeze(-2) - hz).norm(dim=-1), hz_present,
                                         uav_dist, uav_mask.expand_as(uav_dist), segment, path, arrived)
        if separation:
            nearest_uav.append(nearest(new_q, uav_dist))
        score, discount, q = score + discount * reward, discount * gamma, new_q
    terminal = -(q - goal).norm(dim=-1).square() / (2 * (start - goal).norm(dim=-1).clamp(min=1e-6) * cfg.v0 * cfg.dt)
    score = score + discount * torch.where(arrived, torch.zeros_like(terminal), terminal)
    return (score, torch.stack(nearest_uav, -2)) if separation else score


def barrier_choice(score: torch.Tensor, clearance: torch.Tensor, margin: float, rate: float) -> torch.Tensor:
    """``[*B, n]``: the candidate each UAV flies under a discrete-time barrier on its predicted clearance.

    The barrier of a candidate after ``h`` imagined steps is
    ``b_h = min(c_h^moving - margin, c_h^static)`` (:func:`lookahead_scores`' clearances, ``h = 0``
    now): the margin covers what the constant-velocity prediction of a moving neighbour misses,
    while parked UAVs and hazards are predicted exactly (until a redraw). A candidate is safe
    when its imagined flight keeps ``b_h >= (1 - rate)^h min(b_0, 0)`` for every ``h = 1 .. H``:
    it never enters the margin, and a UAV already inside it leaves at least at ``rate`` per step
    (the discrete-time control barrier condition ``b_{h+1} >= (1 - rate) b_h`` where ``b_h < 0``).
    Each UAV flies its best-scoring safe candidate; without one, the candidate of least violation
    ``max_c min_h (b_h - (1 - rate)^h min(b_0, 0))``, and among equal violations the best score.
    Ties go to the first candidate.

    Args:
        score: ``[*B, n, A]`` candidate scores.
        clearance: ``[*B, n, A, H + 1, 2]`` predicted clearances (moving, static).
        margin: the barrier's margin to moving neighbours, ``>= 0``.
        rate: in ``(0, 1]``.

    Examples:
        >>> import torch
        >>> score = torch.tensor([[3.0, 2.0, 1.0]])
        >>> moving = torch.tensor([[[0.6, -0.1], [0.6, 0.2], [0.6, 0.5]]])  # [n=1, A=3, H + 1 = 2]
        >>> clearance = torch.stack([moving, torch.ones_like(moving)], -1)
        >>> barrier_choice(score, clearance, margin=0.1, rate=1.0)  # candidate 0 would touch
        tensor([1])
        >>> barrier_choice(score, clearance, margin=0.6, rate=1.0)  # none safe: the farthest
        tensor([2])
    """
    return slack_choice(score, barrier_slack(clearance, margin, rate))


def slack_choice(score: torch.Tensor, slack: torch.Tensor) -> torch.Tensor:
    """``[*B, n]``: :func:`barrier_choice` from the candidates' :func:`barrier_slack` ``[*B, n, A]``.

    Examples:
        >>> import torch
        >>> slack_choice(torch.tensor([[3.0, 2.0, 1.0]]), torch.tensor([[-0.1, 0.2, 0.3]]))
        tensor([1])
        >>> slack_choice(torch.tensor([[3.0, 2.0, 1.0]]), torch.tensor([[-0.3, -0.2, -0.2]]))  # none safe
        tensor([1])
    """
    safe = slack >= 0
    best_slack = slack.amax(-1, keepdim=True)
    allowed = torch.where(safe.any(-1, keepdim=True), safe, slack >= best_slack)
    return torch.where(allowed, score, torch.full_like(score, -math.inf)).argmax(-1)


def barrier_slack(clearance: torch.Tensor, margin: float, rate: float) -> torch.Tensor:
    """``[*B, n, A]``: how far each candidate keeps inside :func:`barrier_choice`'s condition (``>= 0``: safe).

    ``min_h (b_h - (1 - rate)^h min(b_0, 0))`` over the imagined steps ``h = 1 .. H``, with
    ``b_h = min(c_h^moving - margin, c_h^static)``.

    Examples:
        >>> import torch
        >>> moving = torch.tensor([[[0.6, -0.1], [0.6, 0.2]]])  # [n=1, A=2, H + 1 = 2]
        >>> barrier_slack(torch.stack([moving, torch.ones_like(moving)], -1), margin=0.1, rate=1.0)
        tensor([[-0.2000,  0.1000]])
    """
    b = torch.minimum(clearance[..., 0] - margin, clearance[..., 1])
    steps = torch.arange(1, b.shape[-1], device=b.device, dtype=b.dtype)
    floor = (1.0 - rate) ** steps * b[..., :1].clamp(max=0.0)
    return (b[..., 1:] - floor).amin(-1)
