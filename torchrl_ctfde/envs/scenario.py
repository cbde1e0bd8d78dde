"""Scenario parameters and seeded, batched scenario sampling for :class:`UAVPathfindingEnv`.

The defaults follow the paper (section III-C, V-A) and, where the paper gives no number, the
figures of the authors' code (the project's design notes; ``V0 = 1``, step ``0.1``, goal
threshold ``0.5``, UAV radius ``0.2``, hazard radius ``0.5``, threat margin ``0.4``, completion
bonus ``3``, threat constant ``0.3``, ``||ubar|| <= 5``). Values neither source gives (world box,
neighbourhood radius, altitude band, path-length budget, constraint penalty) are ours and are
marked as such below.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Tuple

import torch

from torchrl_ctfde.envs.ifds import TANGENT_FRAMES
from torchrl_ctfde.validation import check_choice, require

__all__ = [
    "OBSERVATION_LAYOUTS",
    "ScenarioConfig",
    "sample_starts",
    "sample_goals",
    "sample_hazards",
    "draw_hazard_randoms",
    "place_hazards",
]


#: Layouts of the per-UAV observation (:attr:`ScenarioConfig.observation`).
OBSERVATION_LAYOUTS = ("relative", "absolute")


@dataclass
class ScenarioConfig:
    """Everything about a UAV pathfinding instance that is not the batch layout.

    Args:
        rho_u: UAV (orb) radius ``rho_u``. Authors' code: 0.2.
        rho_o: hazard (sphere) radius ``rho_o``. Authors' code: 0.5.
        d_nei: neighbourhood radius ``d_nei``: UAVs and hazards closer than this are
            neighbours (obstacles of the IFDS step, entries of the observation, members of the
            mean field). Ours: 2.0 (the paper gives no number).
        d_thr: threat distance ``d_thr`` of eq. (10)-(11). Authors' code: 0.4.
        d_com: completion distance ``d_com`` of eq. (15). Authors' code: 0.5.
        r_a: threat-zone constant of eq. (10)-(11). Authors' code: 0.3.
        r_in: in-contact constant of the authors' code: a UAV inside a hazard or touching another
            UAV gets ``(d - rho) / rho - r_in`` on top of eq. (10)/(11) (the paper's threat term
            alone makes a collision cheaper than a detour, and the learned policy flies through).
            ``0`` drops the term. Authors' code: 1.0.
        r_b: completion bonus of eq. (15), paid once, on the step a UAV enters its target area
            (a UAV that has arrived is parked: it hovers on its goal and earns no further reward;
            paid on every step inside the area, as eq. (15) reads literally, the bonus would make
            delaying the last UAV the best policy). Authors' code: 3.0.
        r_c: path-constraint penalty of ``r_con``. Ours: 0.5.
        le_min: minimum path segment length ``Le_min`` of eq. (3); not applied to a UAV that is
            already inside its target area (it is allowed to hover there). Ours: 0.02.
        h_min: minimum flight altitude ``h_min`` of eq. (4). Ours: 0.5.
        h_max: maximum flight altitude ``h_max`` of eq. (4). Ours: 3.5.
        le_total: total path length budget ``Le_total`` of eq. (5). Ours: 30.0.
        dt: sampling time ``Delta T``. Authors' code: 0.1.
        v0: speed of the initial (goal-seeking) flow. Authors' code: 1.0.
        u_max: bound on the disturbed flow speed ``||ubar||``. Authors' code: 5.0.
        velocity_decay: ``lambda`` of the moving-obstacle velocity decay ``exp(-Gamma/lambda)``.
            Authors' code: 8.0.
        surface_floor: floor of the surface distance ``||p - p_c|| - rho_ic`` inside eq. (9.1)
            for a UAV outside the obstacle. Taken literally, eq. (9.1) sends ``eta`` and ``tau`` to
            zero as a UAV nears a surface, so the repulsion vanishes exactly where it is needed
            (with the action box mid-point, 3.7 UAV contacts per six-UAV instance); flooring the
            distance keeps the modulation impenetrable (0.66 contacts). ``0`` restores the
            literal formula. Ours: 0.4.
        world_low: lower corner ``(x, y, z)`` of the world box. Ours: ``(-5, -5, 0)``.
        world_high: upper corner ``(x, y, z)`` of the world box. Ours: ``(5, 5, 4)``.
        start_x: ``(low, high)`` x-band where the UAVs start. Ours: ``(-4.5, -3.5)``.
        target_x: ``(low, high)`` x-band of the target areas. Ours: ``(3.5, 4.5)``.
        hazard_x: ``(low, high)`` x-band where hazards appear (between starts and targets).
            Ours: ``(-3, 3)``.
        spawn_margin: extra clearance between a newly drawn hazard and every UAV and target,
            on top of ``rho_u + rho_o`` (so a new hazard never encloses or touches a UAV).
        hazard_candidates: number of candidate places tried per hazard slot at each redraw;
            a slot whose candidates all fail the clearance test is left empty for that period.
        goal_spacing: distance between the goals of UAVs that share a target area. Ours:
            ``2 rho_u + d_thr + 0.1`` when left ``None``, so UAVs parked at a shared target
            area are outside each other's threat zone.
        tangent_frame: ``"obstacle"`` (default): the tangent direction ``kappa`` of eq. (9.1) is
            read in each obstacle's local frame, as in the paper's reference IFDS and the
            authors' code, so ``phi`` picks the side on which each obstacle is passed;
            ``"world"``: in world coordinates (one global swirl direction; the ablation, and
            what actors saved before this field existed were trained with). See
            :mod:`torchrl_ctfde.envs.ifds`.
        observation: layout of the observation ``z^i`` of eq. (7). ``"relative"`` (default):
            goal, start and hazards as vectors from the UAV, scale-normalised (see
            :func:`~torchrl_ctfde.envs.observation.build_observation`); ``"absolute"``: eq. (7)
            read literally, world coordinates unscaled (what actors saved before this field
            existed were trained with).
        ifds_margin: clearance the IFDS keeps beyond every contact radius: the planner flows around
            spheres of radius ``rho_ij + ifds_margin`` (UAVs) and ``rho_ik + ifds_margin``
            (hazards), while contacts, the reward and the hazards' spawn test keep ``rho_ij`` and
            ``rho_ik``. The modulation only keeps a UAV on or outside the sphere it flows around, and
            a discrete step or a moving neighbour can cross that surface, so a planner whose sphere is
            the contact sphere grazes it (two UAVs side by side at exactly ``rho_ij`` touch at every
            other step). Must be below ``goal_spacing - rho_ij`` (a UAV parked on its goal at a
            shared target must not cover its neighbour's goal) and ``d_nei - rho_ik``. A UAV parks
            anywhere within ``d_com`` of its goal, so even below that bound a parked UAV's grown
            sphere can reach a neighbour's goal: in crowded target areas (U12 sharing four targets)
            a margin makes IFDS stagnation short of the goal more frequent (``benchmarks/README.md``,
            Table II). Ours: ``0`` (the paper's IFDS,
            which plans around the contact spheres); ``search=cem`` sets ``0.15``, the margin
            the tuned constant scores best with (``benchmarks/ifds_margin.py``).

    Examples:
        >>> from torchrl_ctfde.envs import ScenarioConfig
        >>> cfg = ScenarioConfig(rho_o=0.6, d_nei=2.5)
        >>> cfg.rho_ik, round(cfg.rho_ij, 2)
        (0.8, 0.4)
        >>> ScenarioConfig(h_min=3.0, h_max=2.0)
        Traceback (most recent call last):
        ...
        ValueError: h_min must be < h_max (h_max=2.0), got 3.0.
    """

    rho_u: float = 0.2
    rho_o: float = 0.5
    d_nei: float = 2.0
    d_thr: float = 0.4
    d_com: float = 0.5
    r_a: float = 0.3
    r_in: float = 1.0
    r_b: float = 3.0
    r_c: float = 0.5
    le_min: float = 0.02
    h_min: float = 0.5
    h_max: float = 3.5
    le_total: float = 30.0
    dt: float = 0.1
    v0: float = 1.0
    u_max: float = 5.0
    velocity_decay: float = 8.0
    surface_floor: float = 0.4
    world_low: Tuple[float, float, float] = (-5.0, -5.0, 0.0)
    world_high: Tuple[float, float, float] = (5.0, 5.0, 4.0)
    start_x: Tuple[float, float] = (-4.5, -3.5)
    target_x: Tuple[float, float] = (3.5, 4.5)
    hazard_x: Tuple[float, float] = (-3.0, 3.0)
    spawn_margin: float = 0.1
    hazard_candidates: int = 16
    goal_spacing: float | None = None
    tangent_frame: str = "obstacle"
    observation: str = "relative"
    ifds_margin: float = 0.0

    def __post_init__(self):
        check_choice("tangent_frame", self.tangent_frame, TANGENT_FRAMES)
        check_choice("observation", self.observation, OBSERVATION_LAYOUTS)
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, str):
                continue
            if isinstance(v, (list, tuple)):
                v = tuple(float(x) for x in v)
                setattr(self, f.name, v)
                require(all(math.isfinite(x) for x in v), f.name, "finite", v)
            elif isinstance(v, float) or isinstance(v, int):
                require(math.isfinite(v), f.name, "finite", v)
        for name in ("rho_u", "rho_o", "d_nei", "d_com", "dt", "v0", "u_max", "velocity_decay", "le_total"):
            require(getattr(self, name) > 0, name, "> 0", getattr(self, name))
        for name in ("d_thr", "r_a", "r_in", "r_b", "r_c", "le_min", "spawn_margin"):
            require(getattr(self, name) >= 0, name, ">= 0", getattr(self, name))
        require(int(self.hazard_candidates) >= 1, "hazard_candidates", ">= 1", self.hazard_candidates)
        for name in ("world_low", "world_high"):
            require(len(getattr(self, name)) == 3, name, "a 3-tuple (x, y, z)", getattr(self, name))
        require(
            all(lo < hi for lo, hi in zip(self.world_low, self.world_high)),
            "world_low",
            f"< world_high on every axis (world_high={self.world_high})",
            self.world_low,
        )
        for name in ("start_x", "target_x", "hazard_x"):
            v = getattr(self, name)
            require(len(v) == 2 and v[0] <= v[1], name, "a (low, high) pair with low <= high", v)
            require(
                self.world_low[0] <= v[0] and v[1] <= self.world_high[0],
                name,
                f"inside the world's x range [{self.world_low[0]}, {self.world_high[0]}]",
                v,
            )
        require(self.h_min < self.h_max, "h_min", f"< h_max (h_max={self.h_max})", self.h_min)
        require(
            self.world_low[2] <= self.h_min and self.h_max <= self.world_high[2],
            "h_min/h_max",
            f"inside the world's z range [{self.world_low[2]}, {self.world_high[2]}]",
            (self.h_min, self.h_max),
        )
        require(
            self.d_nei > self.rho_ik + self.d_thr,
            "d_nei",
            f"> rho_u + rho_o + d_thr = {self.rho_ik + self.d_thr:g} (a hazard's threat zone must "
            "lie inside the neighbourhood)",
            self.d_nei,
        )
        if self.goal_spacing is None:
            self.goal_spacing = 2 * self.rho_u + self.d_thr + 0.1
        require(self.goal_spacing > 0, "goal_spacing", "> 0", self.goal_spacing)
        bound = min(self.goal_spacing - self.rho_ij, self.d_nei - self.rho_ik)
        require(0 <= self.ifds_margin < bound, "ifds_margin",
                f"in [0, {bound:g}) (min(goal_spacing - 2 rho_u, d_nei - rho_u - rho_o))", self.ifds_margin)

    @property
    def rho_ij(self) -> float:
        """Collision radius between two UAVs, ``2 rho_u``."""
        return 2 * self.rho_u

    @property
    def rho_ik(self) -> float:
        """Collision radius between a UAV and a hazard, ``rho_u + rho_o``."""
        return self.rho_u + self.rho_o

    @property
    def flight_band(self) -> Tuple[float, float]:
        """Altitude band used for starts, targets and hazard centres (inside ``[h_min, h_max]``)."""
        margin = min(0.5, 0.25 * (self.h_max - self.h_min))
        return self.h_min + margin, self.h_max - margin


def _uniform(gen, shape, low, high, device):
    return low + (high - low) * torch.rand(shape, generator=gen, device=device)


def _start_lattice(cfg: ScenarioConfig, n_uavs: int) -> tuple[tuple[int, int, int], tuple[float, ...], float]:
    """Cells per axis and cell sizes of the start lattice, and the jitter (fraction of a cell)."""
    y_lo, y_hi = cfg.world_low[1] + 1.0, cfg.world_high[1] - 1.0
    z_lo, z_hi = cfg.flight_band
    lengths = (max(cfg.start_x[1] - cfg.start_x[0], 1e-3), y_hi - y_lo, max(z_hi - z_lo, 1e-3))
    # the largest cubic cell such that enough cells fit (one x-layer while that suffices)
    size = max(lengths)
    while True:
        counts = tuple(max(1, int(length // size)) for length in lengths)
        if counts[1] * counts[2] >= n_uavs:
            counts = (1,) + counts[1:]
        if counts[0] * counts[1] * counts[2] >= n_uavs:
            break
        size *= 0.97
    cells = tuple(length / c for length, c in zip(lengths, counts))
    clearance = 2 * cfg.rho_u + 0.1
    smallest = min(c for c, k in zip(cells, counts) if k > 1) if max(counts) > 1 else max(cells)
    jitter = max(0.0, min(0.25, 0.5 * (1 - clearance / smallest)))
    return counts, cells, jitter


def sample_starts(cfg: ScenarioConfig, num_envs: int, n_uavs: int, gen: torch.Generator, device) -> torch.Tensor:
    """Draws start positions ``[num_envs, n_uavs, 3]`` on a jittered lattice in the start band.

    The UAVs occupy a random subset of the cells of a lattice over the start band (a single
    y-z layer unless the swarm needs more), jittered by at most a quarter cell and never more than
    keeps neighbouring starts ``2 rho_u + 0.1`` apart, so starts never overlap whatever
    ``n_uavs`` is.
    """
    (nx, ny, nz), (cx, cy, cz), jitter = _start_lattice(cfg, n_uavs)
    pick = torch.rand(num_envs, nx * ny * nz, generator=gen, device=device).argsort(-1)[:, :n_uavs]
    ix, iy, iz = pick // (ny * nz), (pick // nz) % ny, pick % nz
    noise = _uniform(gen, (num_envs, n_uavs, 3), -jitter, jitter, device)
    y0, z0 = cfg.world_low[1] + 1.0, cfg.flight_band[0]
    x = cfg.start_x[0] + (ix.to(noise.dtype) + 0.5 + noise[..., 0]) * cx
    if nx == 1:
        x = _uniform(gen, (num_envs, n_uavs), *cfg.start_x, device)
    y = y0 + (iy.to(noise.dtype) + 0.5 + noise[..., 1]) * cy
    z = z0 + (iz.to(noise.dtype) + 0.5 + noise[..., 2]) * cz
    return torch.stack([x, y, z], -1)


def sample_goals(
    cfg: ScenarioConfig, num_envs: int, n_uavs: int, n_targets: int, gen: torch.Generator, device
) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Draws ``n_targets`` target areas and one goal per UAV.

    Every target area gets at least one UAV (UAV ``i`` goes to area ``perm[i] mod D``). UAVs
    sharing an area get goals on a small lattice around the area centre, ``goal_spacing`` apart,
    filling height and depth (z, x) before width (y), so that areas side by side along y stay
    apart and parked UAVs do not collide.

    Returns:
        ``(targets [B, D, 3], goals [B, I, 3], assignment [B, I] int64)``.
    """
    s = cfg.goal_spacing
    y_lo, y_hi = cfg.world_low[1] + 1.0, cfg.world_high[1] - 1.0
    z_lo, z_hi = cfg.flight_band
    max_z = 1 + int((z_hi - z_lo) // s)
    # x layers are centred on the area: keep them inside the world and clear of the hazard band
    room_x = min(cfg.target_x[0] - cfg.hazard_x[1], cfg.world_high[0] - cfg.target_x[1])
    max_x = 1 + int(max(2 * room_x, 0.0) // s)
    area = torch.arange(n_targets, device=device)
    group = (n_uavs - 1 - area) // n_targets + 1  # UAVs per area
    nz = group.clamp(max=max_z)
    nx = torch.div(group + nz - 1, nz, rounding_mode="floor").clamp(max=max_x)
    ext_z = (nz - 1).float() * s
    # area centres: one y-slot each, shuffled, jittered; z so the lattice stays in the band
    slot = (y_hi - y_lo) / n_targets
    order = torch.rand(num_envs, n_targets, generator=gen, device=device).argsort(-1)
    ty = y_lo + (order.float() + _uniform(gen, (num_envs, n_targets), 0.4, 0.6, device)) * slot
    u = torch.rand(num_envs, n_targets, generator=gen, device=device)
    tz = (z_lo + ext_z / 2) + u * ((z_hi - z_lo) - ext_z).clamp(min=0)
    tx = _uniform(gen, (num_envs, n_targets), *cfg.target_x, device)
    targets = torch.stack([tx, ty, tz], -1)
    perm = torch.rand(num_envs, n_uavs, generator=gen, device=device).argsort(-1)
    assignment = perm % n_targets
    rank = perm // n_targets  # rank of the UAV within its area
    nz_i, nx_i = nz[assignment], nx[assignment]
    ny_i = torch.div(group[assignment] + nz_i * nx_i - 1, nz_i * nx_i, rounding_mode="floor")
    iz = rank % nz_i
    ix = torch.div(rank, nz_i, rounding_mode="floor") % nx_i
    iy = torch.div(rank, nz_i * nx_i, rounding_mode="floor")
    offset = torch.stack(
        [
            (ix.float() - (nx_i - 1).float() / 2) * s,
            (iy.float() - (ny_i - 1).float() / 2) * s,
            (iz.float() - (nz_i - 1).float() / 2) * s,
        ],
        -1,
    )
    goals = torch.gather(targets, 1, assignment.unsqueeze(-1).expand(-1, -1, 3)) + offset
    return targets, goals, assignment


def draw_hazard_randoms(
    cfg: ScenarioConfig, num_envs: int, n_hazards: Tuple[int, int], gen: torch.Generator, device
) -> Tuple[torch.Tensor, torch.Tensor]:
    """The random part of one hazard redraw: candidate centres and the number of hazards.

    Returns:
        ``(candidates [B, K_max, C, 3], count [B, 1] int64)`` with ``C = cfg.hazard_candidates``,
        drawn from ``gen`` in the order :func:`sample_hazards` draws them.
    """
    k_min, k_max = n_hazards
    c = int(cfg.hazard_candidates)
    z_lo, z_hi = cfg.flight_band
    lo = torch.tensor([cfg.hazard_x[0], cfg.world_low[1] + 0.5, z_lo], device=device)
    hi = torch.tensor([cfg.hazard_x[1], cfg.world_high[1] - 0.5, z_hi], device=device)
    cand = lo + (hi - lo) * torch.rand(num_envs, k_max, c, 3, generator=gen, device=device)
    count = torch.randint(k_min, k_max + 1, (num_envs, 1), generator=gen, device=device)
    return cand, count


def place_hazards(
    cfg: ScenarioConfig, candidates: torch.Tensor, count: torch.Tensor, uav_pos: torch.Tensor, goals: torch.Tensor
) -> Tuple[torch.Tensor, torch.Tensor]:
    """The deterministic part of one hazard redraw: the first clear candidate of each slot.

    A candidate is clear when it is at least ``rho_u + rho_o + spawn_margin`` from every UAV and
    every goal; the first ``count`` slots that have a clear candidate are used.

    Returns:
        ``(centres [B, K_max, 3], mask [B, K_max] bool)``.
    """
    num_envs, k_max, c, _ = candidates.shape
    keep_out = torch.cat([uav_pos, goals], 1)  # [B, I + I, 3]
    d = torch.cdist(candidates.reshape(num_envs, k_max * c, 3), keep_out).amin(-1).reshape(num_envs, k_max, c)
    valid = d >= cfg.rho_u + cfg.rho_o + cfg.spawn_margin
    first = valid.to(torch.uint8).argmax(-1)  # first valid candidate (0 if none)
    found = valid.any(-1)
    centres = torch.gather(candidates, 2, first[..., None, None].expand(-1, -1, 1, 3)).squeeze(2)
    mask = (torch.arange(k_max, device=candidates.device) < count) & found
    centres = torch.where(mask.unsqueeze(-1), centres, torch.zeros_like(centres))
    return centres, mask


def sample_hazards(
    cfg: ScenarioConfig,
    num_envs: int,
    n_hazards: Tuple[int, int],
    uav_pos: torch.Tensor,
    goals: torch.Tensor,
    gen: torch.Generator,
) -> Tuple[torch.Tensor, torch.Tensor]:
    """Draws a new hazard set: ``K ~ U{k_min..k_max}`` spheres at random places.

    :func:`draw_hazard_randoms` then :func:`place_hazards`: a new hazard never encloses (or
    touches) a UAV and never covers a target; a slot with no clear candidate stays empty until
    the next redraw.

    Returns:
        ``(centres [B, K_max, 3], mask [B, K_max] bool)``; empty slots have centre ``0`` and
        mask ``False``.
    """
    candidates, count = draw_hazard_randoms(cfg, num_envs, n_hazards, gen, uav_pos.device)
    return place_hazards(cfg, candidates, count, uav_pos, goals)
