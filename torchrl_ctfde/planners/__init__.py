"""Non-learning planners (baselines): fixed-parameter IFDS, RRT* (OMPL), ACO, ORCA-3D (RVO2-3D).

Every planner but fixed IFDS implements :class:`Planner` (``plan(state) -> PlanResult``) and runs in
closed loop through :class:`PlannerController` on :class:`PositionCommandEnv`.
"""
from torchrl_ctfde.planners.aco import ACOPlanner
from torchrl_ctfde.planners.base import PLAN_STATUSES, InstanceState, Planner, PlannerController, PlanResult
from torchrl_ctfde.planners.fixed_ifds import FixedIFDSPolicy
from torchrl_ctfde.envs.position_command import PositionCommandEnv
from torchrl_ctfde.planners.orca import ORCAPlanner
from torchrl_ctfde.planners.rrt_star import RRTStarPlanner

__all__ = [
    "ACOPlanner",
    "FixedIFDSPolicy",
    "InstanceState",
    "ORCAPlanner",
    "PLAN_STATUSES",
    "PlanResult",
    "Planner",
    "PlannerController",
    "PositionCommandEnv",
    "RRTStarPlanner",
]
