"""Non-learning planners (baselines): fixed-parameter IFDS; RRT*, ACO and ORCA-3D to come."""
from torchrl_ctfde.planners.fixed_ifds import FixedIFDSPolicy

__all__ = ["FixedIFDSPolicy"]
