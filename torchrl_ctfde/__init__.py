"""torchrl_ctfde: multi-agent RL for multi-UAV pathfinding in stochastic environments, on TorchRL."""

__version__ = "0.1.0"
