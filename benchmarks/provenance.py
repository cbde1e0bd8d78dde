"""Which commit a result came from: recorded beside every committed table, figure and JSON."""
from __future__ import annotations

import subprocess
from pathlib import Path

__all__ = ["source_commit"]

ROOT = Path(__file__).resolve().parents[1]


def source_commit() -> str:
    """Short hash of ``HEAD``, with ``+dirty`` when the library, configs or benchmarks differ from it.

    Examples:
        >>> len(source_commit()) >= 7
        True
    """
    def git(*args):
        return subprocess.run(["git", *args], capture_output=True, text=True, cwd=ROOT).stdout.strip()

    try:
        head = git("rev-parse", "--short", "HEAD")
        dirty = git("status", "--porcelain", "--", "torchrl_ctfde", "benchmarks/*.py", "checkpoints")
    except OSError:
        return "unknown"
    return (head or "unknown") + ("+dirty" if dirty else "")
