"""One interface for every non-learning planner, and the closed loop that flies their plans.

A :class:`Planner` looks at one instance (:class:`InstanceState`) and returns a :class:`PlanResult`:
one waypoint path per UAV, or a failure status saying why there is none. :class:`PlannerController`
flies the plans on :class:`~torchrl_ctfde.envs.position_command.PositionCommandEnv`.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence

import torch
from tensordict import TensorDictBase

from torchrl_ctfde.envs.scenario import ScenarioConfig
from torchrl_ctfde.validation import check_int, check_number, require

__all__ = [
    "PLAN_STATUSES",
    "InstanceState",
    "PlanResult",
    "Planner",
    "PlannerController",
    "segment_clearance",
]

#: Statuses a planner may report per UAV. ``"exact"`` and ``"approximate"`` come with a path
#: (an approximate path ends short of the goal); the others come without one.
PLAN_STATUSES = (
    "exact",
    "approximate",
    "parked",
    "start_invalid",
    "goal_invalid",
    "timeout",
    "no_path",
    "error",
)


def segment_clearance(a: torch.Tensor, b: torch.Tensor, centres: torch.Tensor) -> torch.Tensor:
    """Distance from each segment ``a -> b`` to each point of ``centres``.

    Args:
        a, b: ``[*S, 3]`` segment ends.
        centres: ``[M, 3]`` points (sphere centres).

    Returns:
        ``[*S, M]`` shortest distances.

    Examples:
        >>> import torch
        >>> a, b = torch.tensor([[-1.0, 0.0, 0.0]]), torch.tensor([[1.0, 0.0, 0.0]])
        >>> segment_clearance(a, b, torch.tensor([[0.0, 0.5, 0.0], [3.0, 0.0, 0.0]])).tolist()
        [[0.5, 2.0]]
    """
    ab = (b - a).unsqueeze(-2)  # [*S, 1, 3]
    ac = centres - a.unsqueeze(-2)  # [*S, M, 3]
    t = ((ac * ab).sum(-1) / (ab * ab).sum(-1).clamp(min=1e-12)).clamp(0.0, 1.0)
    return (ac - t.unsqueeze(-1) * ab).norm(dim=-1)


@dataclass
class InstanceState:
    """What a planner sees of one instance at one moment.

    Args:
        position: ``[n, 3]`` UAV positions.
        velocity: ``[n, 3]`` UAV velocities.
        goal: ``[n, 3]`` goals.
        hazard_position: ``[k, 3]`` centres of the hazards present now (``k`` may be 0).
        active: ``[n]`` bool, UAVs still flying (not yet in their target area).
        scenario: the instance's constants (radii, altitude band, world box, speed).
        step: env step at which the state was taken.

    Examples:
        >>> import torch
        >>> from torchrl_ctfde.envs import ScenarioConfig
        >>> s = InstanceState(torch.zeros(2, 3), torch.zeros(2, 3), torch.ones(2, 3), torch.zeros(0, 3),
        ...                   torch.ones(2, dtype=torch.bool), ScenarioConfig())
        >>> s.n_uavs, tuple(s.obstacles(clearance=0.1)[0].shape)
        (2, (0, 3))
    """

    position: torch.Tensor
    velocity: torch.Tensor
    goal: torch.Tensor
    hazard_position: torch.Tensor
    active: torch.Tensor
    scenario: ScenarioConfig
    step: int = 0

    @property
    def n_uavs(self) -> int:
        """Number of UAVs."""
        return int(self.position.shape[0])

    @classmethod
    def from_tensordict(
        cls, tensordict: TensorDictBase, scenario: ScenarioConfig, env_index: int = 0, step: int = 0
    ) -> "InstanceState":
        """Reads env ``env_index`` of an output of :class:`~torchrl_ctfde.envs.UAVPathfindingEnv`.

        Args:
            tensordict: a ``reset``/``step_mdp`` output (root keys, not ``"next"``).
            scenario: the env's :class:`ScenarioConfig`.
            env_index: which env of the batch.
            step: step counter to store.
        """
        td = tensordict[env_index] if tensordict.batch_dims else tensordict
        mask = td.get(("hazards", "mask"))[..., 0]
        return cls(
            position=td.get(("agents", "position")).detach().float().cpu(),
            velocity=td.get(("agents", "velocity")).detach().float().cpu(),
            goal=td.get(("agents", "goal")).detach().float().cpu(),
            hazard_position=td.get(("hazards", "position"))[mask].detach().float().cpu(),
            active=~td.get(("agents", "info", "reached"))[..., 0].detach().cpu(),
            scenario=scenario,
            step=step,
        )

    def bounds(self, quantum: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
        """Search box: the world box in ``x, y`` (grown to hold every UAV and goal: the env's goal
        lattice of a large swarm can reach past the box) and the altitude band in ``z``.

        Args:
            quantum: round the grown ``x, y`` bounds outward to multiples of this (lattices).

        Returns:
            ``(low [3], high [3])``.
        """
        cfg = self.scenario
        xy = torch.cat([self.position, self.goal], 0)[:, :2]
        box_lo, box_hi = torch.tensor(cfg.world_low[:2]), torch.tensor(cfg.world_high[:2])
        lo, hi = torch.minimum(box_lo, xy.min(0).values), torch.maximum(box_hi, xy.max(0).values)
        if quantum > 0:
            lo = box_lo - torch.ceil((box_lo - lo) / quantum - 1e-6).clamp(min=0) * quantum
            hi = box_hi + torch.ceil((hi - box_hi) / quantum - 1e-6).clamp(min=0) * quantum
        return torch.cat([lo, torch.tensor([cfg.h_min])]), torch.cat([hi, torch.tensor([cfg.h_max])])

    def obstacles(self, clearance: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
        """Static obstacles of a path search, with the collision radii a UAV centre must keep out of.

        The hazards (radius ``rho_u + rho_o``) and the UAVs parked in their target areas (radius
        ``2 rho_u``), each inflated by ``clearance``.

        Returns:
            ``(centres [m, 3], radii [m])``.
        """
        hazards, parked = self.hazard_position.reshape(-1, 3), self.position[~self.active]
        radii = torch.cat([torch.full((hazards.shape[0],), self.scenario.rho_ik + clearance),
                           torch.full((parked.shape[0],), self.scenario.rho_ij + clearance)])
        return torch.cat([hazards, parked], 0), radii

    def obstacles_for(self, uav: int, clearance: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`obstacles` for one UAV's search, with the margin given up where the UAV is already in it.

        A UAV that is outside every collision radius but inside a ``clearance`` margin (a hazard
        appeared next to it) must still be able to leave: around such a UAV the radius shrinks to
        just under its distance, never below the collision radius itself. The same holds at its
        goal: a UAV parked anywhere within ``d_com`` of its own goal may sit inside the margin of a
        neighbour's goal, which stays reachable as long as it is outside the collision radius.
        """
        centres, radii = self.obstacles(clearance)
        _, hard = self.obstacles(0.0)
        for point in (self.position[uav], self.goal[uav]):
            dist = (centres - point).norm(dim=-1)
            radii = torch.where(dist <= radii, torch.maximum(hard, dist - 1e-3), radii)
        return centres, radii


@dataclass
class PlanResult:
    """Output of :meth:`Planner.plan`: one path (or a failure status) per UAV.

    Args:
        paths: per UAV, ``[L, 3]`` waypoints starting at the UAV's position, or ``None``.
        status: per UAV, one of :data:`PLAN_STATUSES`.
        time: wall-clock seconds the plan took (all UAVs).
        info: free-form extras (iterations, tree sizes...).
    """

    paths: List[Optional[torch.Tensor]]
    status: List[str]
    time: float = 0.0
    info: Dict[str, float] = field(default_factory=dict)

    def __post_init__(self):
        if len(self.paths) != len(self.status):
            raise ValueError(f"paths and status must have one entry per UAV, got {len(self.paths)} and {len(self.status)}.")
        bad = [s for s in self.status if s not in PLAN_STATUSES]
        require(not bad, "status entries", f"in {PLAN_STATUSES}", bad)

    @property
    def ok(self) -> List[bool]:
        """Per UAV: has a path to fly (exact, approximate) or needs none (parked)."""
        return [s in ("exact", "approximate", "parked") for s in self.status]

    @property
    def failures(self) -> List[tuple[int, str]]:
        """``(uav, status)`` of every UAV whose plan does not reach its goal (approximate included)."""
        return [(i, s) for i, s in enumerate(self.status) if s not in ("exact", "parked")]


class Planner:
    """Base class of the non-learning planners.

    Subclasses implement :meth:`plan_uavs`, which plans for the active UAVs of an instance; the
    public :meth:`plan` adds timing, parked UAVs and turns any exception of a subclass into
    ``"error"`` statuses so that a table is never lost to one bad instance.

    Attributes:
        name: short name used in tables.
        replan_every_step: reactive methods (ORCA) plan one step at a time.
    """

    name = "planner"
    replan_every_step = False

    def plan(self, state: InstanceState) -> PlanResult:
        """Plans for every UAV of an instance.

        Args:
            state: the instance now.

        Returns:
            a :class:`PlanResult`; parked UAVs get status ``"parked"`` and a one-point path.
        """
        t0 = time.perf_counter()
        n = state.n_uavs
        paths: List[Optional[torch.Tensor]] = [state.position[i : i + 1].clone() for i in range(n)]
        status = ["parked"] * n
        active = [i for i in range(n) if bool(state.active[i])]
        info: Dict[str, float] = {}
        if active:
            try:
                got_paths, got_status, info = self.plan_uavs(state, active)
            except Exception as err:  # a failure record, never a crash of the whole table
                got_paths, got_status = [None] * len(active), ["error"] * len(active)
                info = {"error": f"{type(err).__name__}: {err}"}
            for i, p, s in zip(active, got_paths, got_status):
                paths[i], status[i] = p, s
        return PlanResult(paths, status, time.perf_counter() - t0, info)

    def plan_uavs(self, state: InstanceState, uavs: Sequence[int]):
        """Plans for the UAVs ``uavs`` (indices of active UAVs).

        Returns:
            ``(paths, statuses, info)`` with one path/status per entry of ``uavs``.
        """
        raise NotImplementedError

    def reset(self) -> None:
        """Forgets anything kept between plans of an instance (called before each instance)."""


class PlannerController:
    """Runs a :class:`Planner` in closed loop: plan, re-plan on hazard changes, follow the paths.

    Re-plans happen at the start, whenever the hazards change, whenever a UAV parks in its target
    area (it becomes a static obstacle of the others' plans), when a UAV has yielded for
    ``retry_interval`` steps in a row, and ``retry_interval`` steps after a plan with failures.

    Call it with the env's current tensordict; it returns the ``[num_envs=1, n, 3]`` position
    command of every UAV: at most ``max_speed * dt`` further along its path, or its position (no usable plan).

    The path planners plan each UAV among the hazards only; to keep the flying UAVs apart the
    controller applies fixed-priority yielding (``yield_distance``): UAV ``i`` holds its position
    for the step when its command would come closer than ``yield_distance`` to the command of a
    UAV ``j < i`` (already decided this step) or to any other UAV's current position. UAV 0 never
    yields, so there is no deadlock among yielding UAVs; contacts that remain are counted by the
    env as usual.

    Args:
        planner: the planner.
        scenario: the env's scenario (speed, ``dt``).
        max_speed: path-following speed (default ``scenario.v0``).
        retry_interval: steps between re-plans of an instance with failed UAVs.
        yield_distance: centre distance under which a UAV yields to another (default
            ``2 rho_u + 0.05``); ``0`` disables yielding.

    Attributes:
        planning_time: total wall-clock seconds spent in :meth:`Planner.plan` (the tables' Ti.).
        n_plans: number of plans.
        failures: ``(step, uav, status)`` of every failed UAV plan.

    Examples:
        >>> import torch
        >>> from torchrl_ctfde.planners import ACOPlanner, PlannerController, PositionCommandEnv
        >>> env = PositionCommandEnv(num_envs=1, n_uavs=2, n_targets=1, max_steps=30, seed=0)
        >>> from torchrl_ctfde.evaluation import reset_scene
        >>> td = reset_scene(env, start=torch.tensor([[-1.0, -1.0, 2.0], [-1.0, 1.0, 2.0]]),
        ...                  goal=torch.tensor([[1.0, -1.0, 2.0], [1.0, 1.0, 2.0]]))
        >>> ctrl = PlannerController(ACOPlanner(n_ants=8, n_iterations=3, seed=0), env.scenario)
        >>> cmd = ctrl(td)
        >>> cmd.shape, ctrl.n_plans
        (torch.Size([1, 2, 3]), 1)
        >>> float((cmd[0] - td["agents", "position"][0]).norm(dim=-1).max()) <= 0.1 + 1e-6
        True
    """

    def __init__(
        self,
        planner: Planner,
        scenario: ScenarioConfig,
        max_speed: float | None = None,
        retry_interval: int = 5,
        yield_distance: float | None = None,
    ):
        if not isinstance(planner, Planner):
            raise TypeError(f"planner must be a Planner, got {type(planner).__name__}.")
        self.planner, self.scenario = planner, scenario
        self.retry_interval = check_int("retry_interval", retry_interval)
        self.max_speed = check_number("max_speed", scenario.v0 if max_speed is None else max_speed, 0, low_open=True)
        yd = scenario.rho_ij + 0.05 if yield_distance is None else yield_distance
        self.yield_distance = check_number("yield_distance", yd, 0)
        self.reset()

    def reset(self) -> None:
        """Forgets the current plans and counters (call before each instance)."""
        self.planner.reset()
        self.planning_time = 0.0
        self.n_plans = 0
        self.failures: List[tuple[int, int, str]] = []
        self._paths: List[Optional[torch.Tensor]] | None = None
        self._next: List[int] = []
        self._hazards: torch.Tensor | None = None
        self._active: torch.Tensor | None = None
        self._waiting: List[int] = []
        self._last_plan_step = 0
        self._any_failed = False
        self._step = 0

    def _needs_plan(self, state: InstanceState) -> bool:
        if self._paths is None or self.planner.replan_every_step:
            return True
        # the hazards changed, a UAV parked (a new static obstacle) or yielded too long (go around)
        if not torch.equal(self._hazards, state.hazard_position) or not torch.equal(self._active, state.active):
            return True
        if any(w >= self.retry_interval for w in self._waiting):
            return True
        return self._any_failed and self._step - self._last_plan_step >= self.retry_interval

    def _replan(self, state: InstanceState) -> None:
        result = self.planner.plan(state)
        self.planning_time += result.time
        self.n_plans += 1
        self.failures.extend((self._step, i, s) for i, s in result.failures)
        self._any_failed = bool(result.failures)
        self._paths = [p if ok else None for p, ok in zip(result.paths, result.ok)]
        self._next = [1] * state.n_uavs  # waypoint 0 is where the UAV was when planned
        self._hazards = state.hazard_position.clone()
        self._active = state.active.clone()
        self._waiting = [0] * state.n_uavs
        self._last_plan_step = self._step

    def _advance(self, i: int, pos: torch.Tensor) -> torch.Tensor:
        path = self._paths[i]
        if path is None:
            return pos.clone()
        budget = self.max_speed * self.scenario.dt
        p, k = pos.clone(), self._next[i]
        while budget > 1e-9 and k < path.shape[0]:
            d = float((path[k] - p).norm())
            if d <= budget:
                p, budget, k = path[k].clone(), budget - d, k + 1
            else:
                p = p + (path[k] - p) * (budget / d)
                budget = 0.0
        self._next[i] = k
        return p

    def __call__(self, tensordict: TensorDictBase) -> torch.Tensor:
        state = InstanceState.from_tensordict(tensordict, self.scenario, 0, self._step)
        if self._needs_plan(state):
            self._replan(state)
        n = state.n_uavs
        cmd = state.position.clone()
        for i in range(n):
            if not bool(state.active[i]):
                continue
            cursor = self._next[i]
            proposal = self._advance(i, state.position[i])
            if self.yield_distance > 0 and n > 1:
                # where the others will be: this step's commands for j < i, current positions for j > i
                others = torch.cat([cmd[:i], state.position[i + 1 :]], 0)
                after = (others - proposal).norm(dim=-1)
                before = (others - state.position[i]).norm(dim=-1)
                if bool(((after < self.yield_distance) & (after < before)).any()):
                    self._next[i] = cursor
                    self._waiting[i] += 1
                    continue
            self._waiting[i] = 0
            cmd[i] = proposal
        self._step += 1
        return cmd.unsqueeze(0).to(tensordict.device if tensordict.device is not None else "cpu")
