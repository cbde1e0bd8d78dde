"""Plots a person would rather look at than read: 3-D trajectories over time (the paper's Fig. 3)."""
from __future__ import annotations

import math
from pathlib import Path
from typing import Sequence

import numpy as np
from tensordict import TensorDictBase

__all__ = ["plot_trajectories_3d", "pyplot", "save_figure"]


def pyplot():
    """``matplotlib.pyplot`` on the file-only Agg backend (no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path: str | Path, dpi: int) -> Path:
    """Lays out ``fig``, writes it to ``path`` (creating the folder) and closes it."""
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    pyplot().close(fig)
    return path


def _sphere(ax, centre, radius, color):
    u, v = np.mgrid[0 : 2 * math.pi : 16j, 0 : math.pi : 9j]
    ax.plot_wireframe(
        centre[0] + radius * np.cos(u) * np.sin(v),
        centre[1] + radius * np.sin(u) * np.sin(v),
        centre[2] + radius * np.cos(v),
        color=color,
        linewidth=0.4,
        alpha=0.6,
    )


def plot_trajectories_3d(
    rollout: TensorDictBase,
    path: str | Path,
    env_index: int = 0,
    snapshots: Sequence[float] = (1 / 3, 2 / 3, 1.0),
    title: str | None = None,
) -> Path:
    """Saves a figure with one 3-D panel per snapshot: paths so far, the hazards of that moment, targets.

    Args:
        rollout: ``[num_envs, T]`` rollout of :class:`UAVPathfindingEnv`.
        path: image file to write (PNG, PDF, ...).
        env_index: which env of the batch to draw.
        snapshots: fractions of the episode at which to draw a panel.
        title: figure title.

    Returns:
        the written path.

    Examples:
        >>> import tempfile, os
        >>> from torchrl_ctfde.envs import UAVPathfindingEnv
        >>> from torchrl_ctfde.evaluation import plot_trajectories_3d
        >>> from torchrl_ctfde.planners import FixedIFDSPolicy
        >>> env = UAVPathfindingEnv(num_envs=1, seed=0)
        >>> td = env.rollout(200, FixedIFDSPolicy())
        >>> out = plot_trajectories_3d(td, os.path.join(tempfile.mkdtemp(), "fig3.png"))
        >>> out.exists()
        True
    """
    plt = pyplot()
    td = rollout[env_index]
    done = td.get(("next", "done"))[..., 0].cpu().numpy()
    T = int(np.argmax(done)) + 1 if done.any() else done.shape[0]
    start = td.get(("agents", "position"))[:1].cpu().numpy()
    pos = np.concatenate([start, td.get(("next", "agents", "position"))[:T].cpu().numpy()], 0)  # [T+1, n, 3]
    goals = td.get(("agents", "goal"))[0].cpu().numpy()
    targets = td.get(("targets", "position"))[0].cpu().numpy()
    hz_pos = td.get(("next", "hazards", "position"))[:T].cpu().numpy()
    hz_mask = td.get(("next", "hazards", "mask"))[:T, :, 0].cpu().numpy()
    hz_rad = td.get(("next", "hazards", "radius"))[:T, :, 0].cpu().numpy()
    collisions = td.get(("next", "agents", "info", "collisions"))[:T, :, 0].cpu().numpy()
    n = pos.shape[1]
    colors = plt.cm.tab10(np.arange(n) % 10)
    fig = plt.figure(figsize=(5.2 * len(snapshots), 5.0))
    lo, hi = pos.reshape(-1, 3).min(0) - 0.5, pos.reshape(-1, 3).max(0) + 0.5
    for p_idx, frac in enumerate(snapshots):
        t = max(1, min(T, int(round(frac * T))))
        ax = fig.add_subplot(1, len(snapshots), p_idx + 1, projection="3d")
        for i in range(n):
            ax.plot(pos[: t + 1, i, 0], pos[: t + 1, i, 1], pos[: t + 1, i, 2], color=colors[i], linewidth=1.5)
            ax.scatter(*pos[0, i], color=colors[i], marker="o", s=18)
            ax.scatter(*pos[t, i], color=colors[i], marker="^", s=30)
            ax.scatter(*goals[i], color=colors[i], marker="x", s=25)
        ax.scatter(targets[:, 0], targets[:, 1], targets[:, 2], color="k", marker="*", s=90, label="target areas")
        for k in np.nonzero(hz_mask[t - 1])[0]:
            _sphere(ax, hz_pos[t - 1, k], hz_rad[t - 1, k], "red")
        ax.set(xlim=(lo[0], hi[0]), ylim=(lo[1], hi[1]), zlim=(lo[2], hi[2]), xlabel="x", ylabel="y", zlabel="z",
               title=f"t = {t} steps, collisions so far: {int(collisions[t - 1].sum())}")
        ax.set_box_aspect(tuple(hi - lo))  # true proportions: hazards are spheres
        if p_idx == 0:
            ax.legend(loc="upper left", fontsize=8)
    if title:
        fig.suptitle(title)
    return save_figure(fig, path, dpi=110)
