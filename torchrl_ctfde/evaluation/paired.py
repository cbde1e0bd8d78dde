"""Paired comparisons on held-out instances: every method flies the same seeded instances and is
measured instance by instance against a tuned constant, with a 95% Student-t interval.

Pairing removes the spread between instances (some scenes are hard for every method), so a
difference of a few percent is resolved on 100 instances where two unpaired means overlap.
"""
from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path
from typing import Dict, Sequence

import numpy as np
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_ctfde.envs import ACTION_HIGH, ACTION_LOW, ScenarioConfig
from torchrl_ctfde.envs.episodes import episode_summary, reset_instances
from torchrl_ctfde.evaluation.backends import evaluate
from torchrl_ctfde.evaluation.instances import InstanceSpec, PolicyMethod
from torchrl_ctfde.evaluation.metrics import METRIC_NAMES
from torchrl_ctfde.planners.tuned_ifds import TunedIFDSPolicy

__all__ = [
    "HELDOUT_SEEDS",
    "SECOND_HELDOUT_SEEDS",
    "TUNING_SEEDS",
    "ci95",
    "fly",
    "heldout_spec",
    "paired_row",
    "t_quantile",
    "tuned_constant",
    "tuned_constant_in",
]

#: The held-out instances (never used for training, tuning or validation) and a second set.
HELDOUT_SEEDS = tuple(range(10_000, 10_100))
SECOND_HELDOUT_SEEDS = tuple(range(30_000, 30_100))
#: The instances the tuned constant is picked on.
TUNING_SEEDS = tuple(range(20_000, 20_032))
_T975_SMALL = (12.7062, 4.3027, 3.1824, 2.7764)  # df 1-4, where the expansion below is too coarse


def t_quantile(df: int) -> float:
    """The 0.975 quantile of Student's t with ``df`` degrees of freedom (two-sided 95%).

    Exact to 4 decimals for ``df <= 4``, a Cornish-Fisher expansion around the normal quantile
    (error below 5e-4) beyond.

    Examples:
        >>> round(t_quantile(4), 3), round(t_quantile(99), 3)
        (2.776, 1.984)
    """
    if df < 1:
        raise ValueError(f"t_quantile: df must be >= 1, got {df}.")
    if df <= len(_T975_SMALL):
        return _T975_SMALL[df - 1]
    z = 1.959963984540054
    terms = ((z**3 + z) / 4, (5 * z**5 + 16 * z**3 + 3 * z) / 96, (3 * z**7 + 19 * z**5 + 17 * z**3 - 15 * z) / 384,
             (79 * z**9 + 776 * z**7 + 1482 * z**5 - 1920 * z**3 - 945 * z) / 92160)
    return z + sum(c / df ** (k + 1) for k, c in enumerate(terms))


def ci95(values) -> Dict[str, float]:
    """Mean of ``values`` and the half-width of its 95% Student-t interval (NaN for one value).

    Examples:
        >>> ci95([1.0, 2.0, 3.0])
        {'mean': 2.0, 'ci95': 2.484..., 'n': 3}
    """
    v = np.asarray(values, dtype=float).ravel()
    if v.size < 2:
        return {"mean": float(v.mean()), "ci95": math.nan, "n": int(v.size)}
    return {"mean": float(v.mean()), "ci95": float(t_quantile(v.size - 1) * v.std(ddof=1) / math.sqrt(v.size)),
            "n": int(v.size)}


def heldout_spec(max_steps: int = 300, ifds_margin: float = 0.0, n_uavs: int = 6, change_interval: int = 15) -> InstanceSpec:
    """The scene of the held-out instances (the paper's default U6/V15), its IFDS keeping ``ifds_margin``.

    The spec's ``seed`` is a placeholder: :func:`fly` sets it per instance.

    Examples:
        >>> heldout_spec(ifds_margin=0.15).scenario.ifds_margin, heldout_spec().n_uavs
        (0.15, 6)
    """
    return InstanceSpec(n_uavs=n_uavs, change_interval=change_interval, seed=0, max_steps=max_steps,
                        scenario=ScenarioConfig(ifds_margin=ifds_margin))


def tuned_constant(cache_dir: str | Path, spec: InstanceSpec, seeds: Sequence[int] = TUNING_SEEDS,
                   **tune_kwargs) -> TunedIFDSPolicy:
    """The constant tuned on ``seeds`` in ``spec``'s scene and planner, cached in ``cache_dir``.

    The cache is ``u<n>_v<V>_<tangent frame>_t<max_steps>.json``, with ``_m<ifds_margin>``
    appended when the IFDS keeps a margin; :meth:`TunedIFDSPolicy.load_or_tune` tunes it again
    when the file was tuned for other instances or another planner.

    Examples:
        >>> import tempfile
        >>> spec = heldout_spec(max_steps=20, n_uavs=2)
        >>> tuned = tuned_constant(tempfile.mkdtemp(), spec, seeds=[20000], points=2, progress=False)
        >>> tuned.action.shape, tuned.scores["max_steps"]
        (torch.Size([3]), 20)
    """
    s = spec.scenario
    name = f"u{spec.n_uavs}_v{spec.change_interval}_{s.tangent_frame}_t{spec.max_steps}"
    name += f"_m{s.ifds_margin:g}" if s.ifds_margin else ""
    tune_kwargs.setdefault("progress", False)
    return TunedIFDSPolicy.load_or_tune(Path(cache_dir) / f"{name}.json", seeds, n_uavs=spec.n_uavs,
                                        change_interval=spec.change_interval, max_steps=spec.max_steps,
                                        scenario=s, **tune_kwargs)


def tuned_constant_in(results_dir: str | Path, spec: InstanceSpec,
                      instances: int = len(TUNING_SEEDS)) -> TunedIFDSPolicy:
    """:func:`tuned_constant` on the first ``instances`` seeds from ``TUNING_SEEDS[0]``, cached under ``results_dir``.

    The cache is ``results_dir/tuned_ifds`` for the full 32 instances and
    ``results_dir/tuned_ifds_t<instances>`` for another count (a benchmark's cheaper tuning at a
    large swarm size), so the two never overwrite each other.

    Examples:
        >>> import tempfile
        >>> tuned = tuned_constant_in(tempfile.mkdtemp(), heldout_spec(max_steps=20, n_uavs=2), 1)
        >>> tuned.scores["max_steps"]
        20
    """
    if instances < 1:
        raise ValueError(f"instances must be >= 1, got {instances}.")
    cache = Path(results_dir) / ("tuned_ifds" if instances == len(TUNING_SEEDS) else f"tuned_ifds_t{instances}")
    return tuned_constant(cache, spec, seeds=range(TUNING_SEEDS[0], TUNING_SEEDS[0] + instances))


def fly(method, spec: InstanceSpec, seeds: Sequence[int], record_actions: bool = False) -> Dict[str, np.ndarray]:
    """Per-instance metrics of ``method`` on the instances ``seeds`` of ``spec``'s scene.

    A :class:`~torchrl_ctfde.evaluation.PolicyMethod` flies all instances in one batched env
    (:func:`~torchrl_ctfde.evaluation.reset_instances`: env ``b`` replays seed ``seeds[b]``),
    deterministically; a :class:`~torchrl_ctfde.planners.Planner` flies them one after another
    (:func:`~torchrl_ctfde.evaluation.evaluate`), the same instances.

    Args:
        method: a ``PolicyMethod`` or a ``Planner``.
        spec: the scene (its ``seed`` is replaced by each of ``seeds``).
        seeds: the instances.
        record_actions: also return, over the steps of UAVs not yet arrived, ``action_std`` (std of
            each component over the box width), ``near_bound`` (share of actions with a component
            within 0.01 of a bound) and ``action_mean``; a ``PolicyMethod`` only.

    Returns:
        ``{name: [len(seeds)] array}`` for every :data:`~torchrl_ctfde.evaluation.METRIC_NAMES`.

    Examples:
        >>> from torchrl_ctfde.planners import FixedIFDSPolicy
        >>> got = fly(PolicyMethod(FixedIFDSPolicy(), mode="ctfde"), heldout_spec(max_steps=30, n_uavs=2), [10000, 10001])
        >>> got["return"].shape, sorted(got) == sorted(METRIC_NAMES)
        ((2,), True)
    """
    seeds = [int(s) for s in seeds]
    if not isinstance(method, PolicyMethod):
        if record_actions:
            raise ValueError("fly: record_actions needs a PolicyMethod.")
        rows = evaluate(method, [replace(spec, seed=s) for s in seeds], progress=False)
        return {k: np.array([r[k] for r in rows], dtype=float) for k in METRIC_NAMES}
    env = method.make_env(spec, num_envs=len(seeds))
    actions = []

    def policy(td):
        td = method.policy(td)
        if record_actions:
            flying = ~td.get(("agents", "info", "reached"))[..., 0]
            actions.append(td.get(("agents", "action"))[flying].detach().clone())
        return td

    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        out = {k: v.cpu().numpy() for k, v in episode_summary(env, policy, tensordict=reset_instances(env, seeds)).items()}
    if record_actions:
        a = torch.cat(actions)
        out["action_std"] = (a.std(0) / (ACTION_HIGH - ACTION_LOW)).numpy()
        out["near_bound"] = np.array(float(((a - ACTION_LOW < 0.01) | (ACTION_HIGH - a < 0.01)).any(-1).float().mean()))
        out["action_mean"] = a.mean(0).numpy()
    return out


def paired_row(got: Dict[str, np.ndarray], baseline: np.ndarray) -> Dict:
    """One method's flight (:func:`fly`) summarised against the baseline's returns on the same instances.

    Returns:
        ``return`` (:func:`ci95` over instances), ``success`` and ``collisions`` (means per
        instance), ``paired_vs_tuned`` (:func:`ci95` of the per-instance difference of return per
        UAV, method minus baseline) and ``relative_vs_tuned`` (its mean over the baseline's
        absolute mean return); the action statistics of ``got`` when it has them.

    Examples:
        >>> row = paired_row({"return": np.array([-9.0, -11.0]), "success": np.ones(2), "collisions": np.zeros(2)},
        ...                  baseline=np.array([-10.0, -12.0]))
        >>> row["paired_vs_tuned"]["mean"], row["paired_vs_tuned"]["ci95"], row["relative_vs_tuned"]
        (1.0, 0.0, 0.0909...)
    """
    baseline = np.asarray(baseline, dtype=float)
    diff = got["return"] - baseline
    row = {"return": ci95(got["return"]), "success": float(got["success"].mean()),
           "collisions": float(got["collisions"].mean()), "paired_vs_tuned": ci95(diff),
           "relative_vs_tuned": float(diff.mean() / abs(baseline.mean()))}
    for k in ("action_std", "near_bound", "action_mean"):
        if k in got:
            row[k] = np.asarray(got[k]).tolist()
    return row
