"""Evaluation: the paper's metrics (Re., Co., success, path length) and plots."""
from torchrl_ctfde.evaluation.metrics import METRIC_NAMES, episode_metrics
from torchrl_ctfde.evaluation.plots import plot_trajectories_3d
from torchrl_ctfde.evaluation.runner import rollout_episodes

__all__ = ["METRIC_NAMES", "episode_metrics", "plot_trajectories_3d", "rollout_episodes"]
