"""Evaluation: the paper's metrics (Re., Co., success, path length), the table runner and plots."""
from torchrl_ctfde.evaluation.backends import BACKENDS, EvaluationTask, RowLog, evaluate, evaluate_tasks
from torchrl_ctfde.evaluation.instances import (
    ROW_FIELDS,
    InstanceSpec,
    PolicyMethod,
    evaluate_instance,
    load_actor_checkpoint,
    make_instances,
)
from torchrl_ctfde.evaluation.metrics import METRIC_NAMES, episode_metrics
from torchrl_ctfde.evaluation.paired import HELDOUT_SEEDS, SECOND_HELDOUT_SEEDS, ci95, fly, heldout_spec, paired_row, tuned_constant, tuned_constant_in
from torchrl_ctfde.evaluation.plots import plot_trajectories_3d
from torchrl_ctfde.envs.episodes import episode_summary, reset_instances
from torchrl_ctfde.evaluation.runner import reset_scene, rollout_episodes
from torchrl_ctfde.evaluation.tables import (
    PAPER_TABLE1,
    PAPER_TABLE2,
    SUMMARY_FIELDS,
    CO_NOTE,
    markdown_table,
    not_trained_row,
    read_csv,
    summarize,
    write_csv,
)

__all__ = [
    "BACKENDS",
    "EvaluationTask",
    "HELDOUT_SEEDS",
    "InstanceSpec",
    "METRIC_NAMES",
    "PAPER_TABLE1",
    "PAPER_TABLE2",
    "PolicyMethod",
    "ROW_FIELDS",
    "SECOND_HELDOUT_SEEDS",
    "SUMMARY_FIELDS",
    "ci95",
    "episode_metrics",
    "episode_summary",
    "evaluate",
    "evaluate_instance",
    "evaluate_tasks",
    "fly",
    "heldout_spec",
    "load_actor_checkpoint",
    "make_instances",
    "CO_NOTE",
    "markdown_table",
    "not_trained_row",
    "paired_row",
    "plot_trajectories_3d",
    "read_csv",
    "RowLog",
    "reset_instances",
    "reset_scene",
    "rollout_episodes",
    "summarize",
    "tuned_constant",
    "tuned_constant_in",
    "write_csv",
]
