"""Non-learning planners (baselines): fixed, tuned and lookahead IFDS, RRT* (OMPL), ACO, ORCA-3D (RVO2-3D).

The IFDS baselines are TensorDict policies on :class:`~torchrl_ctfde.envs.UAVPathfindingEnv`:
:class:`FixedIFDSPolicy` (the box mid-point), :class:`TunedIFDSPolicy` (the best constant of a grid
search on tuning instances: the floor a learned policy must clear) and
:class:`LookaheadIFDSPolicy` (an onboard MPC over the IFDS actions: the best planner). The path planners implement
:class:`Planner` (``plan(state) -> PlanResult``) and run in closed loop through
:class:`PlannerController` on :class:`PositionCommandEnv`.
"""
from torchrl_ctfde.planners.aco import ACOPlanner
from torchrl_ctfde.planners.base import PLAN_STATUSES, InstanceState, Planner, PlannerController, PlanResult
from torchrl_ctfde.planners.fixed_ifds import FixedIFDSPolicy
from torchrl_ctfde.planners.lookahead_ifds import LookaheadIFDSPolicy
from torchrl_ctfde.planners.tuned_ifds import TunedIFDSPolicy, action_grid
from torchrl_ctfde.envs.position_command import PositionCommandEnv
from torchrl_ctfde.planners.orca import ORCAPlanner
from torchrl_ctfde.planners.rrt_star import RRTStarPlanner

__all__ = [
    "ACOPlanner",
    "FixedIFDSPolicy",
    "InstanceState",
    "LookaheadIFDSPolicy",
    "ORCAPlanner",
    "PLAN_STATUSES",
    "PlanResult",
    "Planner",
    "PlannerController",
    "PositionCommandEnv",
    "RRTStarPlanner",
    "TunedIFDSPolicy",
    "action_grid",
]
