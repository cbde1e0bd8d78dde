"""Plots of training runs, drawn from the CSVLogger files: learning curves (Fig. 4/5) and the
world-model losses and mean horizon (Fig. 6)."""
from __future__ import annotations

import csv
import functools
from pathlib import Path
from typing import Dict, List, Sequence, Tuple

import numpy as np

from torchrl_ctfde.evaluation.plots import pyplot, save_figure

__all__ = ["read_scalars", "plot_run", "plot_seeds"]


def read_scalars(run_dir: str | Path) -> Dict[str, Tuple[np.ndarray, np.ndarray]]:
    """``{"eval/return": (steps, values), ...}`` from a run's ``scalars/`` CSV files."""
    root = Path(run_dir) / "scalars"
    out = {}
    for f in sorted(root.rglob("*.csv")):
        rows = [r for r in csv.reader(open(f)) if r]
        if rows:
            arr = np.array(rows, dtype=float)
            out[f.relative_to(root).with_suffix("").as_posix()] = (arr[:, 0], arr[:, 1])
    return out


def plot_run(run_dir: str | Path, title: str = "") -> List[Path]:
    """Writes ``learning_curve.png`` (and ``world_model.png`` for model-based runs) into ``run_dir``.

    The evaluation panels carry the run's tuned constant (``eval/tuned_ifds_*``) and, for a run
    with a teacher, the lookahead (``eval/lookahead_*``) as reference lines.
    """
    plt = pyplot()
    run_dir = Path(run_dir)
    s = read_scalars(run_dir)
    panels = [("eval/return", "evaluation return (per UAV)"), ("eval/success", "evaluation success rate"),
              ("eval/collisions", "evaluation collisions / instance"), ("train/episode_return", "training episode return")]
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.4))
    for ax, (key, label) in zip(axes, panels):
        if key in s:
            ax.plot(*s[key], marker="o" if key.startswith("eval") else None, markersize=3, label="learned")
        references = (("eval/tuned_ifds_", "tuned constant", "--"), ("eval/lookahead_", "lookahead (teacher)", ":"))
        for prefix, name, style in references:  # the bar a run must clear, and for a guided run its teacher's
            ref = key.replace("eval/", prefix)
            if key.startswith("eval/") and ref in s:
                ax.axhline(s[ref][1][-1], color="gray", linestyle=style, label=name)
                ax.legend(fontsize=8)
        ax.set_xlabel("env steps")
        ax.set_title(label, fontsize=10)
    fig.suptitle(title)
    written = [save_figure(fig, run_dir / "learning_curve.png", dpi=100)]
    wm = [("loss/world_model_observation", r"$L_\lambda$"), ("loss/world_model_reward", r"$L_\mu$"),
          ("train/horizon_mean", "mean prediction step N")]
    if any(k in s for k, _ in wm):
        fig, axes = plt.subplots(1, 3, figsize=(12, 3.4))
        for ax, (key, label) in zip(axes, wm):
            if key in s:
                ax.plot(*s[key])
            ax.set(xlabel="env steps", title=label)
            if key.startswith("loss"):
                ax.set_yscale("log")
        fig.suptitle(f"{title}: world model and horizon (Fig. 6)")
        written.append(save_figure(fig, run_dir / "world_model.png", dpi=100))
    return written


def plot_seeds(run_dirs: Sequence[str | Path], path: str | Path, key: str = "eval/return", title: str = "") -> Path:
    """Mean +- std over seeds of ``key`` against env steps (steps shared by all runs)."""
    plt = pyplot()
    curves = [read_scalars(d).get(key) for d in run_dirs]
    curves = [c for c in curves if c is not None]
    if not curves:
        raise ValueError(f"no run in {list(map(str, run_dirs))} has logged {key!r}.")
    steps = functools.reduce(np.intersect1d, [c[0] for c in curves])
    values = np.stack([np.interp(steps, c[0], c[1]) for c in curves])
    mean, std = values.mean(0), values.std(0)
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    ax.plot(steps, mean, label=f"mean of {len(curves)} seeds")
    ax.fill_between(steps, mean - std, mean + std, alpha=0.3, label="± std")
    ax.set(xlabel="env steps", ylabel=key, title=title)
    ax.legend()
    return save_figure(fig, path, dpi=100)
