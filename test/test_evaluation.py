"""Tests of the evaluation helpers and of the rollout entry point."""
import csv
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from torchrl_ctfde.envs import UAVPathfindingEnv
from torchrl_ctfde.evaluation import (
    InstanceSpec,
    episode_metrics,
    evaluate_instance,
    plot_trajectories_3d,
    read_csv,
    rollout_episodes,
)
from torchrl_ctfde.planners import FixedIFDSPolicy

ROOT = Path(__file__).resolve().parents[1]


def test_metrics_equal_hand_computation_on_scripted_two_uav_instance():
    env = UAVPathfindingEnv(num_envs=2, n_uavs=2, n_targets=1, n_hazards=(0, 1), max_steps=50, mode="ctfde", seed=0)
    start = torch.tensor([[-1.0, -1.5, 2.0], [-1.0, 1.5, 2.0]])
    # env 0: both UAVs 1.05 from their goals; env 1: UAV 1 is 30 m away, it cannot make it in 50 steps
    goal = torch.stack(
        [start + torch.tensor([1.05, 0.0, 0.0]), start + torch.tensor([[1.05, 0.0, 0.0], [30.0, 0.0, 0.0]])]
    )
    td = env.set_instance(start=start.expand(2, 2, 3), goal=goal)
    rollout = rollout_episodes(env, FixedIFDSPolicy(), tensordict=td)
    rows = episode_metrics(rollout)
    # hand computation: straight flight at V0 dt = 0.1 per step (CTFDE, the UAVs are 3.0 > d_nei
    # apart, so neither disturbs the other); env 0's UAVs enter d_com = 0.5 after 6 steps (0.45 left)
    assert rows[0]["success"] == 1.0 and rows[0]["steps"] == 6
    d = [1.05 - 0.1 * t for t in range(1, 7)]
    per_uav = sum(-x / 1.05 for x in d) + env.scenario.r_b
    assert rows[0]["return"] == pytest.approx(per_uav, abs=1e-4)
    assert rows[0]["return_total"] == pytest.approx(2 * per_uav, abs=1e-4)
    assert rows[0]["collisions"] == 0
    assert rows[0]["path_length"] == pytest.approx(0.6, abs=1e-4)
    assert rows[0]["reached_fraction"] == 1.0
    # env 1 truncates at 50 steps with one UAV home
    assert rows[1]["success"] == 0.0 and rows[1]["steps"] == 50 and rows[1]["reached_fraction"] == 0.5
    far = sum(-(30.0 - 0.1 * t) / 30.0 for t in range(1, 51))
    assert rows[1]["return_total"] == pytest.approx(per_uav + far, abs=1e-3)


def test_plot_writes_png(tmp_path):
    env = UAVPathfindingEnv(num_envs=1, seed=0, max_steps=60)
    out = plot_trajectories_3d(rollout_episodes(env, FixedIFDSPolicy()), tmp_path / "f.png")
    assert out.stat().st_size > 10_000


def _run(*overrides, cwd):
    return subprocess.run(
        [sys.executable, str(ROOT / "examples" / "rollout.py"), f"hydra.run.dir={cwd}", *overrides],
        capture_output=True, text=True, cwd=cwd, timeout=300,
    )


def test_rollout_example_writes_csv_and_plot(tmp_path):
    res = _run("env.num_envs=3", "env.max_steps=300", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    rows = list(csv.DictReader(open(tmp_path / "episodes.csv")))
    assert len(rows) == 3 and all(float(r["steps"]) > 0 for r in rows)
    assert (tmp_path / "trajectories.png").stat().st_size > 10_000


@pytest.mark.parametrize(
    "override,message",
    [("env.n_uavs=0", "n_uavs"), ("env.foo=1", "foo"), ("env.scenario.rho_o=-1", "rho_o"), ("action=[5,1,1]", "action")],
)
def test_rollout_example_bad_override_fails_naming_it(tmp_path, override, message):
    res = _run(override, cwd=tmp_path)
    assert res.returncode != 0
    assert message in res.stderr + res.stdout


# ----------------------------------------------------------------------------- committed tables reproduce
_RESULTS = Path(__file__).resolve().parents[1] / "benchmarks" / "results"
_REPLAYED = ("IFDS (fixed)", "IFDS (tuned)", "ORCA-3D", "CTFDE-MPC", "Dec-DDPG")


@pytest.mark.parametrize("table", ["table1", "table2"])
def test_committed_table_rows_replay_with_this_code(table):
    """A few committed instance rows of each table, flown again, give the committed numbers."""
    sys.path.insert(0, str(_RESULTS.parent))
    import table1 as script

    rows = [r for r in read_csv(_RESULTS / f"{table}_instances.csv") if r["method"] in _REPLAYED and not r["error"]]
    assert rows, f"{table}_instances.csv has none of {_REPLAYED}"
    args = script.build_parser_defaults()
    size = min(int(r["n_uavs"]) for r in rows)
    picked = {}
    for r in rows:  # the first instance of each method in the smallest swarm, at V15
        if int(r["n_uavs"]) == size and int(r["V"]) == 15:
            picked.setdefault(r["method"], r)
    assert len(picked) >= 3, sorted(picked)
    for name, r in picked.items():
        method = script.build_method(name, args, size, 15)
        spec = InstanceSpec(n_uavs=size, change_interval=15, seed=int(r["seed"]), max_steps=args.max_steps)
        got = evaluate_instance(method, spec, name=name)
        assert got["error"] == "", got["error"]
        for key in ("steps", "collisions", "success"):
            assert got[key] == pytest.approx(float(r[key]), abs=1e-6), (name, key)
        assert got["return"] == pytest.approx(float(r["return"]), abs=1e-3), name
