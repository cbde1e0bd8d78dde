"""RRT* with artificial-potential-field (APF) biased sampling, on OMPL's ``RRTstar``.

The paper's RRT* baseline (section V-B) "uses the bias sampling method based on the artificial
potential field function" of Guo et al. (HPO-RRT*). OMPL's Python bindings give no hook into
``RRTstar``'s uniform sampler, but ``RRTstar`` draws a fraction ``goal_bias`` of its samples from
the goal when the goal is a ``GoalSampleableRegion``. :class:`RRTStarPlanner` hands it such a
goal whose ``sampleGoal`` is the APF-biased sampler: with probability ``goal_sample_prob`` the
goal itself, otherwise a uniform random point pushed one ``apf_step`` along the potential-field
force there (unit attraction toward the goal plus the classic repulsion
``k_rep (1/d - 1/d0) / d^2`` from every obstacle whose surface is closer than ``d0``). So a share
``goal_bias`` of the tree's growth is pulled toward the goal and out of the hazards' neighbourhood
and the rest is OMPL's uniform sampling; goal satisfaction stays the real test
``||p - goal|| <= goal_tolerance``. Everything else (steering, near-neighbour rewiring, cost) is
OMPL's; the found path is shortcut by OMPL's ``PathSimplifier`` for ``simplify_time`` seconds.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from torchrl_ctfde.planners.base import InstanceState, Planner

__all__ = ["RRTStarPlanner"]


def _ompl():
    try:
        from ompl import base as ob, geometric as og, util as ou
    except ImportError as err:  # pragma: no cover - depends on the install
        raise ImportError("RRTStarPlanner needs OMPL's Python bindings: pip install ompl") from err
    ou.setLogLevel(ou.LOG_NONE)
    return ob, og


def _positive(name: str, value, allow_zero: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (value >= 0 if allow_zero else value > 0):
        raise ValueError(f"{name} must be a number {'>=' if allow_zero else '>'} 0, got {value!r}.")
    return float(value)


class RRTStarPlanner(Planner):
    """Per-UAV RRT* (OMPL) in the 3-D world box, with an APF-biased goal sampler.

    Each active UAV gets its own search in ``R^3`` bounded by the world box in ``x, y`` and by
    ``[h_min, h_max]`` in ``z`` (:meth:`InstanceState.bounds`); a state is valid when it is outside every hazard inflated to
    ``rho_u + rho_o + clearance`` (and outside the UAVs parked in their target areas, radius
    ``2 rho_u + clearance``). Motions are checked at ``resolution`` (a fraction of the space's
    extent). The UAVs still flying are not obstacles of each other's search (as in the paper's
    baseline); their contacts show up in "Co.".

    Args:
        time_budget: seconds of RRT* per UAV and plan (OMPL keeps improving the path until then).
        goal_bias: share of samples drawn from the APF sampler instead of uniformly.
        goal_sample_prob: probability that an APF sample is the goal itself.
        apf_step: length of the APF push of a sample.
        k_rep: repulsion gain; ``d0``: influence distance of an obstacle's surface.
        range: RRT* maximum edge length (``0``: OMPL's default).
        clearance: margin added to every collision radius.
        goal_tolerance: distance to the goal that counts as reaching it.
        simplify_time: seconds of OMPL ``PathSimplifier`` (shortcutting, smoothing) on the found
            path, after the search (``0``: none). Counted in the planning time.
        resolution: OMPL state-validity checking resolution (fraction of the extent; 0.01 is
            0.15 m in the default world, so a missed cut into an obstacle is under 4 mm deep,
            well inside the default clearance).
        seed: seed of the APF sampler's random numbers; also handed to ``ompl.util.RNG.setSeed``,
            which OMPL honours only before its first random number in the process. A search
            stopped by a wall-clock budget is not reproducible anyway: iteration counts vary
            with the machine's load.

    Examples:
        >>> import torch
        >>> from torchrl_ctfde.envs import ScenarioConfig
        >>> from torchrl_ctfde.planners import InstanceState, RRTStarPlanner
        >>> state = InstanceState(position=torch.tensor([[-3.0, 0.0, 2.0]]), velocity=torch.zeros(1, 3),
        ...     goal=torch.tensor([[3.0, 0.0, 2.0]]), hazard_position=torch.tensor([[0.0, 0.0, 2.0]]),
        ...     active=torch.ones(1, dtype=torch.bool), scenario=ScenarioConfig())
        >>> res = RRTStarPlanner(time_budget=0.05, seed=0).plan(state)
        >>> res.status, bool((res.paths[0][-1] - state.goal[0]).norm() < 0.05)
        (['exact'], True)
    """

    name = "RRT*"

    def __init__(
        self,
        time_budget: float = 0.05,
        goal_bias: float = 0.2,
        goal_sample_prob: float = 0.3,
        apf_step: float = 1.0,
        k_rep: float = 0.5,
        d0: float = 1.0,
        range: float = 1.0,
        clearance: float = 0.1,
        goal_tolerance: float = 0.02,
        simplify_time: float = 0.02,
        resolution: float = 0.01,
        seed: int | None = None,
    ):
        self.time_budget = _positive("time_budget", time_budget)
        if not (isinstance(goal_bias, (int, float)) and 0.0 <= goal_bias <= 1.0):
            raise ValueError(f"goal_bias must be in [0, 1], got {goal_bias!r}.")
        if not (isinstance(goal_sample_prob, (int, float)) and 0.0 <= goal_sample_prob <= 1.0):
            raise ValueError(f"goal_sample_prob must be in [0, 1], got {goal_sample_prob!r}.")
        self.goal_bias, self.goal_sample_prob = float(goal_bias), float(goal_sample_prob)
        self.apf_step = _positive("apf_step", apf_step, allow_zero=True)
        self.k_rep = _positive("k_rep", k_rep, allow_zero=True)
        self.d0 = _positive("d0", d0)
        self.range = _positive("range", range, allow_zero=True)
        self.clearance = _positive("clearance", clearance, allow_zero=True)
        self.goal_tolerance = _positive("goal_tolerance", goal_tolerance)
        self.resolution = _positive("resolution", resolution)
        self.simplify_time = _positive("simplify_time", simplify_time, allow_zero=True)
        self.seed = seed
        self._rng = np.random.default_rng(seed)
        self._ob, self._og = _ompl()
        if seed is not None:
            from ompl import util as ou

            if hasattr(ou, "RNG") and hasattr(ou.RNG, "setSeed"):
                ou.RNG.setSeed(int(seed) + 1)

    def reset(self) -> None:
        self._rng = np.random.default_rng(self.seed)

    # ---------------------------------------------------------------- APF sampler
    def _apf_sample(self, lo, hi, goal, centres, radii) -> np.ndarray:
        if self._rng.random() < self.goal_sample_prob:
            return goal.copy()
        q = lo + (hi - lo) * self._rng.random(3)
        to_goal = goal - q
        force = to_goal / max(np.linalg.norm(to_goal), 1e-9)
        if centres.shape[0]:
            rel = q - centres
            dc = np.linalg.norm(rel, axis=1)
            d = np.maximum(dc - radii, 1e-3)
            near = d < self.d0
            if near.any():
                mag = self.k_rep * (1.0 / d[near] - 1.0 / self.d0) / d[near] ** 2
                force = force + (mag[:, None] * rel[near] / np.maximum(dc[near], 1e-9)[:, None]).sum(0)
        norm = np.linalg.norm(force)
        if norm > 1e-9:
            q = q + self.apf_step * force / norm
        return np.clip(q, lo, hi)

    # ---------------------------------------------------------------- one UAV
    def _plan_one(self, start, goal, lo, hi, centres, radii):
        ob, og = self._ob, self._og
        r2 = radii**2

        def valid_point(p) -> bool:
            if np.any(p < lo - 1e-9) or np.any(p > hi + 1e-9):
                return False
            return bool(centres.shape[0] == 0 or (((centres - p) ** 2).sum(1) > r2).all())

        if not valid_point(start):
            return None, "start_invalid", 0
        if not valid_point(goal):
            return None, "goal_invalid", 0

        space = ob.RealVectorStateSpace(3)
        bounds = ob.RealVectorBounds(3)
        for a in range(3):
            bounds.setLow(a, float(lo[a]))
            bounds.setHigh(a, float(hi[a]))
        space.setBounds(bounds)
        si = ob.SpaceInformation(space)
        si.setStateValidityChecker(lambda s: valid_point(np.array([s[0], s[1], s[2]])))
        si.setStateValidityCheckingResolution(self.resolution)
        si.setup()

        planner_self = self

        class APFGoal(ob.GoalSampleableRegion):
            def __init__(self):
                super().__init__(si)
                self.setThreshold(planner_self.goal_tolerance)

            def distanceGoal(self, s):
                return float(np.sqrt((s[0] - goal[0]) ** 2 + (s[1] - goal[1]) ** 2 + (s[2] - goal[2]) ** 2))

            def sampleGoal(self, s):
                q = planner_self._apf_sample(lo, hi, goal, centres, radii)
                s[0], s[1], s[2] = float(q[0]), float(q[1]), float(q[2])

            def maxSampleCount(self):
                return 1 << 30

        st = space.allocState()
        st[0], st[1], st[2] = (float(v) for v in start)
        pdef = ob.ProblemDefinition(si)
        pdef.addStartState(st)
        goal_region = APFGoal()
        pdef.setGoal(goal_region)
        pdef.setOptimizationObjective(ob.PathLengthOptimizationObjective(si))
        rrt = og.RRTstar(si)
        rrt.setProblemDefinition(pdef)
        rrt.setGoalBias(self.goal_bias)
        if self.range > 0:
            rrt.setRange(self.range)
        rrt.setup()
        rrt.solve(self.time_budget)
        iterations = int(rrt.numIterations()) if hasattr(rrt, "numIterations") else 0
        if not pdef.hasSolution():
            return None, "timeout", iterations
        exact = pdef.hasExactSolution()
        path = pdef.getSolutionPath()
        if self.simplify_time > 0:
            og.PathSimplifier(si).simplify(path, self.simplify_time)
        pts = np.array([[path.getState(k)[j] for j in range(3)] for k in range(path.getStateCount())])
        if exact:
            pts = np.vstack([pts, goal[None]])  # within goal_tolerance: finish on the goal itself
        return torch.as_tensor(pts, dtype=torch.float32), ("exact" if exact else "approximate"), iterations

    def plan_uavs(self, state: InstanceState, uavs: Sequence[int]):
        lo_t, hi_t = state.bounds()
        lo, hi = lo_t.double().numpy(), hi_t.double().numpy()
        paths, statuses, iters = [], [], 0
        for i in uavs:
            centres, radii = state.obstacles_for(i, self.clearance)
            centres, radii = centres.double().numpy(), radii.double().numpy()
            p, s, it = self._plan_one(
                state.position[i].double().numpy(), state.goal[i].double().numpy(), lo, hi, centres, radii
            )
            paths.append(p)
            statuses.append(s)
            iters += it
        return paths, statuses, {"iterations": float(iters)}
