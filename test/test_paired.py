"""Tests of the paired held-out comparison (``torchrl_ctfde.evaluation.paired``)."""
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from torchrl_ctfde.evaluation import PolicyMethod, evaluate_instance, fly, heldout_spec, paired_row, tuned_constant
from torchrl_ctfde.evaluation.paired import HELDOUT_SEEDS, SECOND_HELDOUT_SEEDS, TUNING_SEEDS, ci95, t_quantile
from torchrl_ctfde.planners import FixedIFDSPolicy, ORCAPlanner, TunedIFDSPolicy

ROOT = Path(__file__).resolve().parents[1]


def _t_quantile_by_integration(df: int, p: float = 0.975) -> float:
    """Brute force: the t density integrated on a fine grid (trapezoids), inverted by bisection."""
    log_norm = math.lgamma((df + 1) / 2) - math.lgamma(df / 2) - 0.5 * math.log(df * math.pi)

    def cdf(t: float) -> float:
        x = torch.linspace(0.0, t, 200_001, dtype=torch.float64)
        density = torch.exp(log_norm - (df + 1) / 2 * torch.log1p(x * x / df))
        return 0.5 + float(torch.trapezoid(density, x))

    lo, hi = 0.0, 100.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if cdf(mid) < p else (lo, mid)
    return 0.5 * (lo + hi)


@pytest.mark.parametrize("df", [1, 2, 3, 4, 5, 6, 9, 29, 99])
def test_t_quantile_equals_the_integrated_density(df):
    assert t_quantile(df) == pytest.approx(_t_quantile_by_integration(df), abs=5e-4)


def test_ci95_is_the_hand_t_interval():
    values = np.random.default_rng(0).normal(-55.0, 8.0, size=30)
    n = len(values)
    mean = sum(values) / n
    sd = math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1))
    got = ci95(values)
    assert got["n"] == n and got["mean"] == pytest.approx(mean, abs=1e-12)
    assert got["ci95"] == pytest.approx(_t_quantile_by_integration(n - 1) * sd / math.sqrt(n), rel=2e-4)
    assert math.isnan(ci95([1.0])["ci95"])
    with pytest.raises(ValueError, match="df"):
        t_quantile(0)


def test_seed_sets_are_disjoint():
    assert not set(HELDOUT_SEEDS) & set(SECOND_HELDOUT_SEEDS) and not set(HELDOUT_SEEDS) & set(TUNING_SEEDS)
    assert (HELDOUT_SEEDS[0], len(HELDOUT_SEEDS), SECOND_HELDOUT_SEEDS[0], len(TUNING_SEEDS)) == (10_000, 100, 30_000, 32)


@pytest.mark.parametrize("margin", [0.0, 0.15])
def test_batched_flight_equals_one_instance_at_a_time(margin):
    """``fly`` batches the instances; each env is exactly the instance flown alone."""
    spec = heldout_spec(max_steps=60, ifds_margin=margin, n_uavs=4)
    method = PolicyMethod(FixedIFDSPolicy((0.825, 3.0, 3.0)), mode="ctfde")
    seeds = [10_000, 10_001, 10_002]
    got = fly(method, spec, seeds)
    for b, seed in enumerate(seeds):
        alone = evaluate_instance(method, replace(spec, seed=seed))
        assert alone["error"] == ""
        for key in ("return", "collisions", "success", "steps"):
            assert got[key][b] == pytest.approx(alone[key], abs=1e-4), (seed, key)
    assert len({round(float(r), 4) for r in got["return"]}) == len(seeds)  # different instances


def test_planner_flight_and_paired_row_equal_hand_computation():
    spec = heldout_spec(max_steps=40, n_uavs=3)
    seeds = [10_000, 10_001, 10_002, 10_003]
    orca = fly(ORCAPlanner(), spec, seeds)
    base = fly(PolicyMethod(FixedIFDSPolicy(), mode="ctfde"), spec, seeds)
    rows = [evaluate_instance(ORCAPlanner(), replace(spec, seed=s)) for s in seeds]
    np.testing.assert_allclose(orca["return"], [r["return"] for r in rows], atol=1e-5)
    row = paired_row(orca, base["return"])
    diff = [r["return"] - b for r, b in zip(rows, base["return"])]
    mean = sum(diff) / len(diff)
    half = t_quantile(len(diff) - 1) * math.sqrt(sum((d - mean) ** 2 for d in diff) / (len(diff) - 1) / len(diff))
    assert row["paired_vs_tuned"]["mean"] == pytest.approx(mean, abs=1e-5)
    assert row["paired_vs_tuned"]["ci95"] == pytest.approx(half, abs=1e-5)
    assert row["relative_vs_tuned"] == pytest.approx(mean / abs(base["return"].mean()), abs=1e-6)
    assert row["success"] == pytest.approx(np.mean([r["success"] for r in rows]))
    assert row["collisions"] == pytest.approx(np.mean([r["collisions"] for r in rows]))
    with pytest.raises(ValueError, match="record_actions"):
        fly(ORCAPlanner(), spec, seeds, record_actions=True)


def test_recorded_actions_of_a_constant():
    got = fly(PolicyMethod(FixedIFDSPolicy((0.825, 3.0, 3.0)), mode="ctfde"), heldout_spec(max_steps=30, n_uavs=2),
              [10_000, 10_001], record_actions=True)
    np.testing.assert_allclose(got["action_std"], 0.0, atol=1e-6)
    np.testing.assert_allclose(got["action_mean"], [0.825, 3.0, 3.0], atol=1e-6)
    assert float(got["near_bound"]) == 1.0  # theta and phi sit on the upper bound


def test_tuned_constant_is_cached_per_scene_and_margin(tmp_path, monkeypatch):
    kw = dict(seeds=[20_000, 20_001], points=2)
    plain = tuned_constant(tmp_path, heldout_spec(max_steps=30, n_uavs=2), **kw)
    margin = tuned_constant(tmp_path, heldout_spec(max_steps=30, ifds_margin=0.15, n_uavs=2), **kw)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["u2_v15_obstacle_t30.json", "u2_v15_obstacle_t30_m0.15.json"]
    assert margin.scores["ifds_margin"] == 0.15 and plain.scores.get("ifds_margin", 0.0) == 0.0

    def no_tuning(*args, **kwargs):
        raise AssertionError("tuned again instead of read from the cache")

    monkeypatch.setattr(TunedIFDSPolicy, "tune", no_tuning)
    again = tuned_constant(tmp_path, heldout_spec(max_steps=30, ifds_margin=0.15, n_uavs=2), **kw)
    assert again.action.tolist() == margin.action.tolist()
    # the benchmarks' committed held-out constants load as they are, with and without the margin
    cache = ROOT / "benchmarks" / "results" / "tuned_ifds"
    for m in (0.0, 0.15):
        assert tuned_constant(cache, heldout_spec(ifds_margin=m)).action.tolist() == pytest.approx([0.825, 3.0, 3.0])


def test_tuned_constant_in_names_its_cache_by_the_instance_count(monkeypatch, tmp_path):
    from torchrl_ctfde.evaluation import paired

    calls = []
    monkeypatch.setattr(paired, "tuned_constant", lambda cache, spec, seeds: calls.append((cache, tuple(seeds))))
    spec = paired.heldout_spec(max_steps=20, n_uavs=2)
    paired.tuned_constant_in(tmp_path, spec)
    paired.tuned_constant_in(tmp_path, spec, 8)
    assert calls == [(tmp_path / "tuned_ifds", paired.TUNING_SEEDS), (tmp_path / "tuned_ifds_t8", tuple(range(20_000, 20_008)))]
    with pytest.raises(ValueError, match="instances must be >= 1, got 0"):
        paired.tuned_constant_in(tmp_path, spec, 0)
