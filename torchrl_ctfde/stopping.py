"""Clean stops of long runs: SIGTERM and SIGINT set a flag that the training loop polls.

A signal handler that raises (``KeyboardInterrupt``) lands wherever the interpreter happens to be,
e.g. inside a ``with params.to_module(...)`` block of a loss, and leaves the process in a state
that cannot be checkpointed cleanly. Here the handler only records the signal; the loop of
:func:`torchrl_ctfde.training.train` stops at its next safe point (after the current update or
collection step), writes its checkpoint and raises :class:`TrainingStopped`. Further signals
while that happens are absorbed (one line on stderr), so a second Ctrl-C cannot cut the final
checkpoint write short.

Exit statuses (what ``examples/ctfde_mpc.py`` returns): 0 after SIGTERM (a scheduler's or
``timeout``'s polite stop is not a failure), 130 after SIGINT (the shell's 128 + 2 for Ctrl-C).

This module imports nothing heavy, so a script can install the handlers before it imports torch.

Examples:
    >>> import os, signal
    >>> from torchrl_ctfde import stopping
    >>> stopping.install()
    True
    >>> os.kill(os.getpid(), signal.SIGTERM)  # recorded, not raised
    >>> stopping.requested() == signal.SIGTERM, stopping.exit_status(signal.SIGTERM)
    (True, 0)
    >>> stopping.uninstall()
"""
from __future__ import annotations

import signal
import sys
import threading
from pathlib import Path
from typing import Dict, Optional

__all__ = ["EXIT_STATUS", "TrainingStopped", "clear", "exit_status", "install", "installed", "requested", "uninstall"]

#: Process exit status after a clean stop, per signal.
EXIT_STATUS: Dict[int, int] = {signal.SIGTERM: 0, signal.SIGINT: 130}

_state = {"signum": None, "previous": {}}


def _handler(signum, frame) -> None:
    if _state["signum"] is None:
        _state["signum"] = signum
    else:
        print(f"{signal.Signals(signum).name} ignored: already stopping, the checkpoint is being written",
              file=sys.stderr, flush=True)


def install(signals=(signal.SIGTERM, signal.SIGINT)) -> bool:
    """Installs the flag-setting handlers (idempotent).

    Returns:
        ``True`` if the handlers are in place, ``False`` outside the main thread (where Python
        cannot install signal handlers; the run then stops only when it ends).
    """
    if threading.current_thread() is not threading.main_thread():
        return False
    for s in signals:
        if s not in _state["previous"]:
            _state["previous"][s] = signal.signal(s, _handler)
    return True


def installed() -> bool:
    """Whether :func:`install` has put the handlers in place."""
    return bool(_state["previous"])


def uninstall() -> None:
    """Restores the handlers that :func:`install` replaced and clears the flag."""
    for s, previous in _state["previous"].items():
        signal.signal(s, previous if previous is not None else signal.SIG_DFL)
    _state["previous"].clear()
    clear()


def requested() -> Optional[int]:
    """The first signal received since the last :func:`clear`, or ``None``."""
    return _state["signum"]


def clear() -> None:
    """Forgets a received signal."""
    _state["signum"] = None


def exit_status(signum: int) -> int:
    """The exit status of a clean stop by ``signum`` (:data:`EXIT_STATUS`; 128 + signum otherwise)."""
    return EXIT_STATUS.get(signum, 128 + int(signum))


class TrainingStopped(Exception):
    """Raised by the training loop after a signal, once its checkpoint is written.

    Attributes:
        signum: the signal.
        frames: env steps collected when the loop stopped (the checkpoint holds them all).
        run_dir: the directory to resume (``resume=<run_dir>``).
        exit_status: what the process should exit with (:func:`exit_status`).
    """

    def __init__(self, signum: int, frames: int, run_dir: Path | str):
        self.signum, self.frames, self.run_dir = int(signum), int(frames), Path(run_dir)
        self.exit_status = exit_status(self.signum)
        super().__init__(self.message())

    def __reduce__(self):  # picklable (launchers, worker pools): rebuilt from its fields, not its message
        return type(self), (self.signum, self.frames, self.run_dir)

    def message(self) -> str:
        """The one line a user sees: what stopped the run, where its checkpoint is, how to resume."""
        name = signal.Signals(self.signum).name
        return (f"stopped by {name} at frame {self.frames}; checkpoint at frame {self.frames}; "
                f"resume with resume={self.run_dir}")

    def __str__(self) -> str:
        return self.message()
