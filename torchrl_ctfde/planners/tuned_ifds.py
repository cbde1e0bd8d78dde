"""The tuned-constant IFDS baseline: one action for every UAV and state, picked by a grid search.

This is the bar a learned policy must clear: what a user gets by tuning the three IFDS
parameters by hand for an afternoon, done exhaustively (:meth:`TunedIFDSPolicy.tune`: a 125-point
grid on 32 instances is one batched rollout).
"""
from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Sequence

import torch

from torchrl_ctfde.envs.episodes import COLLISION_PENALTY, episode_summary, penalised_return, reset_instances
from torchrl_ctfde.envs.scenario import ScenarioConfig
from torchrl_ctfde.envs.uav_env import ACTION_HIGH, ACTION_LOW, UAVPathfindingEnv
from torchrl_ctfde.planners.fixed_ifds import FixedIFDSPolicy
from torchrl_ctfde.validation import MODES, check_choice, check_int, check_number

# COLLISION_PENALTY is re-exported: its home is torchrl_ctfde.envs.episodes
__all__ = ["COLLISION_PENALTY", "TunedIFDSPolicy", "action_grid"]


def action_grid(points: int = 5, low: float = ACTION_LOW, high: float = ACTION_HIGH) -> torch.Tensor:
    """The ``points^3`` actions of a regular grid over the action box, corners included.

    Examples:
        >>> from torchrl_ctfde.planners import action_grid
        >>> g = action_grid(3)
        >>> g.shape, g[0].tolist(), g[13].tolist()
        (torch.Size([27, 3]), [0.10000000149011612, 0.10000000149011612, 0.10000000149011612], [1.5499999523162842, 1.5499999523162842, 1.5499999523162842])
    """
    points = check_int("points", points)
    axis = torch.linspace(low, high, points) if points > 1 else torch.tensor([0.5 * (low + high)])
    return torch.cartesian_prod(axis, axis, axis)


class _GridPolicy(FixedIFDSPolicy):
    """Writes action ``grid[b // per_point]`` for env ``b`` (every env of a grid point flies it)."""

    def __init__(self, grid: torch.Tensor, per_point: int):
        super().__init__()
        self.action = grid.repeat_interleave(per_point, 0).unsqueeze(-2)  # [envs, 1, 3]: one per env


class TunedIFDSPolicy(FixedIFDSPolicy):
    """A :class:`FixedIFDSPolicy` whose action was chosen by :meth:`tune`.

    Args:
        action: ``(psi, theta, phi)``.
        mode: the env mode it was tuned in (``"ctfde"``: each UAV plans around the neighbours it
            senses; ``"ctpde"``: around every UAV); fly it in the same mode.
        scores: optional per-grid-point tuning results (what :meth:`tune` records).
        **kwargs: keys, as in :class:`FixedIFDSPolicy`.

    Examples:
        >>> from torchrl_ctfde.planners import TunedIFDSPolicy
        >>> tuned = TunedIFDSPolicy.tune(range(20000, 20002), n_uavs=3, change_interval=15, points=2,
        ...                              max_steps=60, progress=False)
        >>> tuned.action.shape, len(tuned.scores["score"])
        (torch.Size([3]), 8)
        >>> TunedIFDSPolicy.from_dict(tuned.to_dict()).action.tolist() == tuned.action.tolist()
        True
    """

    def __init__(self, action: Sequence[float], mode: str = "ctfde", scores: dict | None = None, **kwargs):
        super().__init__(action, **kwargs)
        self.mode = check_choice("mode", mode, MODES)
        self.scores = scores or {}

    @classmethod
    @torch.no_grad()
    def tune(
        cls,
        seeds: Sequence[int],
        *,
        n_uavs: int = 6,
        change_interval: int = 15,
        n_targets: int = 4,
        mode: str = "ctfde",
        points: int = 5,
        collision_penalty: float = COLLISION_PENALTY,
        max_steps: int = 500,
        n_hazards: Sequence[int] = (3, 5),
        scenario: ScenarioConfig | None = None,
        device: torch.device | str = "cpu",
        progress: bool = True,
    ) -> "TunedIFDSPolicy":
        """Grid search of the constant action on the tuning instances ``seeds``.

        Every grid point of :func:`action_grid` ``(points)`` flies every instance once, all in
        one batched env of ``points^3 x len(seeds)`` envs (each replaying its seeded instance,
        :func:`~torchrl_ctfde.envs.episodes.reset_instances`); a point's score is the
        :func:`~torchrl_ctfde.envs.episodes.penalised_return` of its mean return per UAV and its
        mean number of collisions per instance (Co.), and the best point wins (the first of equal ones).

        Args:
            seeds: the tuning instances (seeded as in the table runner; keep them disjoint from the
                evaluation instances).
            n_uavs, change_interval, n_targets, mode, max_steps, n_hazards, scenario, device: the
                env the policy is tuned in (:class:`~torchrl_ctfde.envs.UAVPathfindingEnv`).
            points: grid points per action component (``5``: 125 actions, corners included).
            collision_penalty: return per UAV that one collision per instance costs in the score.
            progress: show a progress bar over the episode steps.

        Returns:
            the policy, with ``scores``: ``{"action": [[psi, theta, phi], ...], "return",
            "collisions", "success", "score", "seeds", "collision_penalty", "mode"}``.
        """
        seeds = [int(s) for s in seeds]
        if not seeds:
            raise ValueError("seeds must name at least one tuning instance.")
        check_number("collision_penalty", collision_penalty, 0)
        grid = action_grid(points)
        env = UAVPathfindingEnv(
            num_envs=len(grid) * len(seeds), n_uavs=n_uavs, n_targets=min(n_targets, n_uavs), n_hazards=tuple(n_hazards),
            change_interval=change_interval, mode=mode, max_steps=max_steps, scenario=scenario, device=device,
            validate_actions=False, seed=0,
        )
        policy = _GridPolicy(grid, len(seeds)).to(env.device)
        td = reset_instances(env, seeds * len(grid))
        out = episode_summary(env, policy, tensordict=td, progress=progress)
        per_point = {k: out[k].reshape(len(grid), len(seeds)).mean(-1).cpu() for k in ("return", "collisions", "success")}
        score = penalised_return(per_point["return"], per_point["collisions"], collision_penalty)
        best = int(score.argmax())
        scores = {
            "action": grid.tolist(),
            **{k: v.tolist() for k, v in per_point.items()},
            "score": score.tolist(),
            "best": best,
            "seeds": seeds,
            "collision_penalty": float(collision_penalty),
            "mode": mode,
            "n_uavs": n_uavs,
            "change_interval": change_interval,
        }
        return cls(grid[best].tolist(), mode=mode, scores=scores)

    @classmethod
    def load_or_tune(
        cls,
        path: str | os.PathLike,
        seeds: Sequence[int],
        *,
        n_uavs: int = 6,
        change_interval: int = 15,
        max_steps: int = 500,
        scenario: ScenarioConfig | None = None,
        progress: bool = True,
        **tune_kwargs,
    ) -> "TunedIFDSPolicy":
        """The constant saved at ``path`` if it was tuned for the same instances and planner, else :meth:`tune` d now and saved there.

        A saved file is reused when its ``scores`` name the same ``seeds``, ``n_uavs``,
        ``change_interval`` and ``max_steps``, and the same ``scenario.ifds_margin`` (``0`` when not
        recorded) and ``scenario.tangent_frame`` (when recorded): a constant is tuned with the
        planner it flies. A new one records those, and ``tuning_seconds``, in its ``scores``.

        Args:
            path: the JSON file (:meth:`save`).
            seeds, n_uavs, change_interval, max_steps, scenario, progress, **tune_kwargs: :meth:`tune`'s.

        Examples:
            >>> import os, tempfile
            >>> from torchrl_ctfde.envs import ScenarioConfig
            >>> from torchrl_ctfde.planners import TunedIFDSPolicy
            >>> path = os.path.join(tempfile.mkdtemp(), "u3_v15_m0.1.json")
            >>> kw = dict(n_uavs=3, max_steps=40, scenario=ScenarioConfig(ifds_margin=0.1), points=2, progress=False)
            >>> first = TunedIFDSPolicy.load_or_tune(path, range(20000, 20002), **kw)
            >>> again = TunedIFDSPolicy.load_or_tune(path, range(20000, 20002), **kw)  # read, not tuned
            >>> again.scores["tuning_seconds"] == first.scores["tuning_seconds"], again.scores["ifds_margin"]
            (True, 0.1)
        """
        scenario = scenario if scenario is not None else ScenarioConfig()
        seeds = [int(s) for s in seeds]
        path = Path(path)
        if path.is_file():
            tuned = cls.load(path)
            s = tuned.scores
            if (s.get("seeds") == seeds and s.get("n_uavs", n_uavs) == n_uavs
                    and s.get("change_interval", change_interval) == change_interval
                    and s.get("max_steps") == max_steps and s.get("ifds_margin", 0.0) == scenario.ifds_margin
                    and s.get("tangent_frame", scenario.tangent_frame) == scenario.tangent_frame):
                return tuned
        t0 = time.perf_counter()
        tuned = cls.tune(seeds, n_uavs=n_uavs, change_interval=change_interval, max_steps=max_steps,
                         scenario=scenario, progress=progress, **tune_kwargs)
        tuned.scores.update(max_steps=max_steps, tangent_frame=scenario.tangent_frame,
                            ifds_margin=scenario.ifds_margin, tuning_seconds=time.perf_counter() - t0)
        tuned.save(path)
        return tuned

    def to_dict(self) -> dict:
        """The action, mode and tuning scores, JSON-serialisable."""
        return {"action": self.action.tolist(), "mode": self.mode, "scores": self.scores}

    @classmethod
    def from_dict(cls, data: dict) -> "TunedIFDSPolicy":
        """The policy :meth:`to_dict` described."""
        return cls(data["action"], mode=data.get("mode", "ctfde"), scores=data.get("scores"))

    def save(self, path: str | os.PathLike) -> Path:
        """Writes :meth:`to_dict` as JSON."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(self.to_dict(), indent=1))
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> "TunedIFDSPolicy":
        """Reads a file of :meth:`save`."""
        return cls.from_dict(json.loads(Path(path).read_text()))

    def __repr__(self) -> str:
        a = ", ".join(f"{x:.3g}" for x in self.action.tolist())
        return f"{type(self).__name__}(action=({a}), mode={self.mode!r})"

