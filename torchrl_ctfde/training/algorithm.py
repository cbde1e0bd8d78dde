"""The contract between the run harness and a training algorithm.

The harness (:mod:`torchrl_ctfde.training.harness`) seeds, logs, validates, selects, checkpoints
and stops; an algorithm only holds its parts and runs one iteration at a time. A new algorithm is
a subclass of :class:`TrainingAlgorithm` registered in the harness's ``ALGORITHMS`` under its
``algo.trainer`` name.
"""
from __future__ import annotations

import abc
from typing import Dict, List, Optional, Tuple

from tensordict.nn import TensorDictModuleBase

__all__ = ["TrainingAlgorithm"]


class TrainingAlgorithm(abc.ABC):
    """One training algorithm's parts and its iteration, driven by the run harness.

    Attributes:
        actor: the deterministic actor the harness validates and saves (``actor.pt``).
        envs: the envs whose random generators a checkpoint holds.
        progress_unit: what the progress bar counts (``"frames"``, ``"gen"``, ``"round"``...).
        checkpoint_every_iteration: a checkpoint after each iteration (else every
            ``checkpoint.interval_frames`` frames).
        validate_every_iteration: a validation after each iteration (else every
            ``logger.eval_every`` iterations).
        teacher: the planner a guided algorithm learns from, or ``None``; the harness validates it
            once and draws it as a reference line of the learning curves.
    """

    actor: TensorDictModuleBase
    envs: List
    progress_unit: str = "frames"
    checkpoint_every_iteration: bool = False
    validate_every_iteration: bool = False
    teacher: Optional[TensorDictModuleBase] = None

    def start(self, frames: int) -> None:
        """Called once per process before the first iteration, after a resumed state is loaded."""

    @abc.abstractmethod
    def iterations_left(self, frames: int, iteration: int) -> bool:
        """Whether the run's budget allows another iteration."""

    @abc.abstractmethod
    def iteration(self, frames: int) -> Tuple[int, Dict[str, float]]:
        """One iteration (collect, store, update) from ``frames`` frames on.

        Returns:
            the frames it collected and the scalars to log at the new frame count.
        """

    @abc.abstractmethod
    def progress(self, frames: int, iteration: int) -> Tuple[int, int]:
        """``(position, total)`` of the progress bar, in :attr:`progress_unit`."""

    def postfix(self, stats: Dict[str, float]) -> Dict[str, str]:
        """The progress bar's postfix for an iteration's ``stats``."""
        return {}

    @abc.abstractmethod
    def state_dict(self) -> dict:
        """Everything that continues the run besides the counters and random generators."""

    @abc.abstractmethod
    def load_state_dict(self, state: dict) -> None:
        """Restores :meth:`state_dict`."""

    def close(self) -> None:
        """Releases collectors and workers (idempotent)."""
