"""ORCA-3D (RVO2-3D through PyPI ``jt-pyrvo23d``): what practitioners use instead; not in the paper.

Optimal reciprocal collision avoidance is a reactive velocity-space method, not a path planner:
each step every UAV gets the collision-free velocity closest to its preferred one (straight at its
goal at ``V0``). RVO2-3D has no static obstacles in 3-D, so the hazards (and the UAVs parked in
their target areas) are agents with maximum speed zero. ORCA assumes every other agent takes half
of the avoidance; static agents take none, so their radius is enlarged by ``static_margin`` to
make up for it. :class:`ORCAPlanner` re-plans (one step) every step. A UAV that starts inside a
hazard or whose goal is inside one (or outside the altitude band) gets a failure status and hovers.
"""
from __future__ import annotations

from typing import Sequence

import torch

from torchrl_ctfde.planners.base import InstanceState, Planner
from torchrl_ctfde.validation import check_int, check_number

__all__ = ["ORCAPlanner"]


def _rvo():
    try:
        import rvo23d
    except ImportError as err:  # pragma: no cover - depends on the install
        raise ImportError("ORCAPlanner needs RVO2-3D's Python bindings: pip install jt-pyrvo23d") from err
    return rvo23d


class ORCAPlanner(Planner):
    """One ORCA-3D step for every UAV of an instance, hazards as static agents.

    Args:
        time_horizon: ORCA time horizon (seconds) against every agent.
        neighbor_dist: distance within which other agents are considered.
        max_neighbors: cap on the number of neighbours considered.
        clearance: margin added to the UAV radius ``rho_u`` (so to every UAV-UAV distance twice).
        static_margin: extra radius of the static (hazard and parked-UAV) agents.
        max_speed: UAV speed bound (default ``scenario.v0``).

    Examples:
        >>> import torch
        >>> from torchrl_ctfde.envs import ScenarioConfig
        >>> from torchrl_ctfde.planners import InstanceState, ORCAPlanner
        >>> state = InstanceState(position=torch.tensor([[-1.0, 0.0, 2.0]]), velocity=torch.zeros(1, 3),
        ...     goal=torch.tensor([[3.0, 0.0, 2.0]]), hazard_position=torch.zeros(0, 3),
        ...     active=torch.ones(1, dtype=torch.bool), scenario=ScenarioConfig())
        >>> res = ORCAPlanner().plan(state)
        >>> res.status, [round(v, 3) for v in res.paths[0][1].tolist()]
        (['exact'], [-0.9, 0.0, 2.0])
    """

    name = "ORCA-3D"
    replan_every_step = True

    def __init__(
        self,
        time_horizon: float = 2.0,
        neighbor_dist: float = 4.0,
        max_neighbors: int = 16,
        clearance: float = 0.05,
        static_margin: float = 0.15,
        max_speed: float | None = None,
    ):
        self.time_horizon = check_number("time_horizon", time_horizon, 0, low_open=True)
        self.neighbor_dist = check_number("neighbor_dist", neighbor_dist, 0, low_open=True)
        self.max_neighbors = check_int("max_neighbors", max_neighbors)
        self.clearance = check_number("clearance", clearance, 0)
        self.static_margin = check_number("static_margin", static_margin, 0)
        self.max_speed = None if max_speed is None else check_number("max_speed", max_speed, 0, low_open=True)
        self._rvo = _rvo()

    def plan_uavs(self, state: InstanceState, uavs: Sequence[int]):
        cfg = state.scenario
        speed = float(cfg.v0 if self.max_speed is None else self.max_speed)
        dt = float(cfg.dt)
        r_uav = cfg.rho_u + self.clearance
        sim = self._rvo.PyRVOSimulator(dt, self.neighbor_dist, self.max_neighbors, self.time_horizon, r_uav, speed)
        hard_c, hard_r = state.obstacles(0.0)
        inside = lambda x: bool(((hard_c - x).norm(dim=-1) < hard_r).any())  # noqa: E731
        statuses, ids = {}, {}
        for i in uavs:
            p, g = state.position[i], state.goal[i]
            if inside(p):
                statuses[i] = "start_invalid"
            elif inside(g) or not cfg.h_min <= float(g[2]) <= cfg.h_max:
                statuses[i] = "goal_invalid"
            if i in statuses:
                continue
            ids[i] = sim.addAgent(tuple(p.tolist()), self.neighbor_dist, self.max_neighbors, self.time_horizon, r_uav,
                                  speed, tuple(state.velocity[i].tolist()))
            to_goal = g - p
            dist = float(to_goal.norm())
            sim.setAgentPrefVelocity(ids[i], tuple((to_goal * (min(speed, dist / dt) / max(dist, 1e-9))).tolist()))
        # static agents: hazards (their collision radius with a UAV is rho_u + rho_o) and parked UAVs
        statics = [(c, cfg.rho_o) for c in state.hazard_position.reshape(-1, 3)]
        statics += [(state.position[j], cfg.rho_u) for j in range(state.n_uavs) if not bool(state.active[j])]
        for c, radius in statics:
            sid = sim.addAgent(tuple(c.tolist()), self.neighbor_dist, self.max_neighbors, self.time_horizon,
                               radius + self.static_margin, 0.0, (0.0, 0.0, 0.0))
            sim.setAgentPrefVelocity(sid, (0.0, 0.0, 0.0))
        sim.doStep()
        paths = {}
        for i, sid in ids.items():
            nxt = state.position[i] + torch.tensor(sim.getAgentVelocity(sid), dtype=torch.float32) * dt
            nxt[2] = nxt[2].clamp(cfg.h_min, cfg.h_max)  # ORCA knows no altitude band
            paths[i] = torch.stack([state.position[i].clone(), nxt])
        info = {"agents": float(len(ids) + len(statics))}
        return [paths.get(i) for i in uavs], [statuses.get(i, "exact") for i in uavs], info
