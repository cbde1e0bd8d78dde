"""RRT* with artificial-potential-field (APF) biased sampling, on OMPL's ``RRTstar``.

The paper's RRT* baseline (section V-B) "uses the bias sampling method based on the artificial
potential field function" of Guo et al. (HPO-RRT*). OMPL's Python bindings give no hook into
``RRTstar``'s uniform sampler, but ``RRTstar`` draws a fraction ``goal_bias`` of its samples from
the goal when the goal is a ``GoalSampleableRegion``. :class:`RRTStarPlanner` hands it such a
goal whose ``sampleGoal`` is the APF-biased sampler: with probability ``goal_sample_prob`` the
goal itself, otherwise a uniform random point pushed one ``apf_step`` along the potential-field
force there (unit attraction toward the goal plus the classic repulsion
``k_rep (1/d - 1/d0) / d^2`` from every obstacle whose surface is closer than ``d0``). Goal
satisfaction stays the real test ``||p - goal|| <= goal_tolerance``. Everything else (steering,
near-neighbour rewiring, cost, the ``PathSimplifier`` shortcut) is OMPL's.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from torchrl_ctfde.planners.base import InstanceState, Planner
from torchrl_ctfde.validation import check_number

__all__ = ["RRTStarPlanner"]


def _ompl(seed: int | None):
    try:
        from ompl import base as ob, geometric as og, util as ou
    except ImportError as err:  # pragma: no cover - depends on the install
        raise ImportError("RRTStarPlanner needs OMPL's Python bindings: pip install ompl") from err
    ou.setLogLevel(ou.LOG_NONE)
    if seed is not None and hasattr(ou, "RNG") and hasattr(ou.RNG, "setSeed"):
        ou.RNG.setSeed(int(seed) + 1)
    return ob, og


class RRTStarPlanner(Planner):
    """Per-UAV RRT* (OMPL) in the 3-D world box, with an APF-biased goal sampler.

    Each active UAV gets its own search in ``R^3`` bounded by the world box in ``x, y`` and by
    ``[h_min, h_max]`` in ``z`` (:meth:`InstanceState.bounds`); a state is valid when it is outside
    every hazard inflated to ``rho_u + rho_o + clearance`` (and outside the UAVs parked in their
    target areas, radius ``2 rho_u + clearance``). The UAVs still flying are not obstacles of each
    other's search (as in the paper's baseline); their contacts show up in "Co.".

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
        self.time_budget = check_number("time_budget", time_budget, 0, low_open=True)
        self.goal_bias = check_number("goal_bias", goal_bias, 0, 1)
        self.goal_sample_prob = check_number("goal_sample_prob", goal_sample_prob, 0, 1)
        self.apf_step = check_number("apf_step", apf_step, 0)
        self.k_rep = check_number("k_rep", k_rep, 0)
        self.d0 = check_number("d0", d0, 0, low_open=True)
        self.range = check_number("range", range, 0)
        self.clearance = check_number("clearance", clearance, 0)
        self.goal_tolerance = check_number("goal_tolerance", goal_tolerance, 0, low_open=True)
        self.resolution = check_number("resolution", resolution, 0, low_open=True)
        self.simplify_time = check_number("simplify_time", simplify_time, 0)
        self.seed = seed
        self._ob, self._og = _ompl(seed)
        self.reset()

    def reset(self) -> None:
        self._rng = np.random.default_rng(self.seed)

    # ---------------------------------------------------------------- APF sampler
    def _apf_sample(self, lo, hi, goal, centres, radii) -> np.ndarray:
        if self._rng.random() < self.goal_sample_prob:
            return goal.copy()
        q = lo + (hi - lo) * self._rng.random(3)
        to_goal = goal - q
        force = to_goal / max(np.linalg.norm(to_goal), 1e-9)
        rel = q - centres
        dc = np.linalg.norm(rel, axis=1)
        d = np.maximum(dc - radii, 1e-3)
        near = d < self.d0  # none when there is no obstacle
        if near.any():
            mag = self.k_rep * (1.0 / d[near] - 1.0 / self.d0) / d[near] ** 2
            force = force + (mag[:, None] * rel[near] / np.maximum(dc[near], 1e-9)[:, None]).sum(0)
        norm = np.linalg.norm(force)
        if norm > 1e-9:
            q = q + self.apf_step * force / norm
        return np.clip(q, lo, hi)

    # ---------------------------------------------------------------- one UAV
    def _plan_one(self, state: InstanceState, uav: int, lo: np.ndarray, hi: np.ndarray):
        ob, og = self._ob, self._og
        start, goal = state.position[uav].double().numpy(), state.goal[uav].double().numpy()
        centres, radii = (x.double().numpy() for x in state.obstacles_for(uav, self.clearance))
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

        apf_sample = self._apf_sample

        class APFGoal(ob.GoalSampleableRegion):
            def distanceGoal(self, s):
                return float(np.sqrt((s[0] - goal[0]) ** 2 + (s[1] - goal[1]) ** 2 + (s[2] - goal[2]) ** 2))

            def sampleGoal(self, s):
                q = apf_sample(lo, hi, goal, centres, radii)
                s[0], s[1], s[2] = float(q[0]), float(q[1]), float(q[2])

            def maxSampleCount(self):
                return 1 << 30

        st = space.allocState()
        st[0], st[1], st[2] = (float(v) for v in start)
        pdef = ob.ProblemDefinition(si)
        pdef.addStartState(st)
        goal_region = APFGoal(si)  # kept referenced while OMPL calls back into it
        goal_region.setThreshold(self.goal_tolerance)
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
        lo, hi = (b.double().numpy() for b in state.bounds())
        out = [self._plan_one(state, i, lo, hi) for i in uavs]
        return [o[0] for o in out], [o[1] for o in out], {"iterations": float(sum(o[2] for o in out))}
