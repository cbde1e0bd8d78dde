"""Episode metrics of the paper's tables (Re., Co., success, path length, steps) from rollouts."""
from __future__ import annotations

from typing import Dict, List

import torch
from tensordict import TensorDictBase

__all__ = ["episode_metrics", "METRIC_NAMES"]

#: Column names produced by :func:`episode_metrics`.
METRIC_NAMES = ("success", "steps", "return", "return_total", "collisions", "path_length", "reached_fraction")


def episode_metrics(rollout: TensorDictBase) -> List[Dict[str, float]]:
    """Per-episode metrics of a ``[num_envs, T]`` rollout of :class:`UAVPathfindingEnv`.

    Each env's episode ends at its first ``done`` (or at ``T``). For each episode:

    * ``success``: every UAV reached its target area (``terminated``);
    * ``steps``: steps until the end of the episode;
    * ``return``: per-UAV return averaged over UAVs (the tables' "Re."); ``return_total``: summed;
    * ``collisions``: contact onsets of the swarm (the tables' "Co."): each UAV-hazard contact
      and each UAV-UAV pair contact counted once;
    * ``path_length``: mean flown path length per UAV;
    * ``reached_fraction``: fraction of UAVs in their target area at the end.

    Args:
        rollout: output of ``env.rollout(...)`` (``break_when_any_done`` either way).

    Returns:
        one dict per env, keys :data:`METRIC_NAMES`.

    Examples:
        >>> from torchrl_ctfde.envs import UAVPathfindingEnv
        >>> from torchrl_ctfde.evaluation import episode_metrics
        >>> from torchrl_ctfde.planners import FixedIFDSPolicy
        >>> env = UAVPathfindingEnv(num_envs=2, seed=0)
        >>> rows = episode_metrics(env.rollout(300, FixedIFDSPolicy()))
        >>> sorted(rows[0])
        ['collisions', 'path_length', 'reached_fraction', 'return', 'return_total', 'steps', 'success']
    """
    nxt = rollout.get("next")
    done = nxt.get("done")[..., 0]  # [B, T]
    B, T = done.shape
    last = torch.where(done.any(1), done.float().argmax(1), torch.full((B,), T - 1, device=done.device))
    keep = torch.arange(T, device=done.device).unsqueeze(0) <= last.unsqueeze(1)  # [B, T]
    reward = nxt.get(("agents", "reward"))[..., 0]  # [B, T, n]
    per_agent = (reward * keep.unsqueeze(-1)).sum(1)  # [B, n]
    at_end = lambda *key: nxt.get(key)[torch.arange(B), last][..., 0]  # noqa: E731
    out = {
        "success": at_end("terminated").float(),
        "steps": (last + 1).float(),
        "return": per_agent.mean(-1),
        "return_total": per_agent.sum(-1),
        "collisions": at_end("agents", "info", "collisions").sum(-1).float(),
        "path_length": at_end("agents", "info", "path_length").mean(-1),
        "reached_fraction": at_end("agents", "info", "reached").float().mean(-1),
    }
    cols = {k: v.tolist() for k, v in out.items()}
    return [{k: cols[k][b] for k in METRIC_NAMES} for b in range(B)]
