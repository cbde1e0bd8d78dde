"""Tests of the evaluation helpers and of the rollout entry point."""
import csv
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from torchrl_ctfde.envs import UAVPathfindingEnv
from torchrl_ctfde.evaluation import (
    METRIC_NAMES,
    InstanceSpec,
    PolicyMethod,
    episode_metrics,
    episode_summary,
    evaluate_instance,
    plot_trajectories_3d,
    read_csv,
    reset_instances,
    reset_scene,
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
    td = reset_scene(env, start=start.expand(2, 2, 3), goal=goal)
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


def test_episode_summary_equals_stored_rollout_metrics_on_episodes_with_contacts():
    """The streamed summary is the stored rollout's metrics, Co. included (a running count, not onsets)."""
    env = UAVPathfindingEnv(num_envs=4, n_uavs=12, max_steps=150, seed=0)
    seeds = [1, 2, 3, 4]
    rows = episode_metrics(rollout_episodes(env, FixedIFDSPolicy(), tensordict=reset_instances(env, seeds)))
    summary = episode_summary(env, FixedIFDSPolicy(), tensordict=reset_instances(env, seeds))
    # contacts, a success and a truncation, so that no field can match vacuously
    assert sum(row["collisions"] for row in rows) > 0
    assert {row["success"] for row in rows} == {0.0, 1.0}
    assert sorted(summary) == sorted(METRIC_NAMES)
    for name in METRIC_NAMES:
        expected = torch.tensor([row[name] for row in rows])
        torch.testing.assert_close(summary[name], expected, atol=1e-4, rtol=1e-5, msg=lambda m: f"{name}: {m}")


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
_CHECKPOINTS = Path(__file__).resolve().parents[1] / "checkpoints"
_LEARNED = {"CTFDE-MPC": "ctfde_mpc", "IFDS residual search": "ifds_residual_search", "Dec-DDPG": "dec_ddpg",
            "Planner-guided (DAgger)": "lookahead_distillation"}
_REPLAYED = ("IFDS (fixed)", "IFDS (tuned)", "IFDS (tuned, margin)", "ORCA-3D", *_LEARNED)


def _table_method(name: str, n_uavs: int, V: int, row_args: dict):
    """A table row's method, from the library and the committed files: a planner, a cell's tuned constant, an actor."""
    from torchrl_ctfde.evaluation import load_actor_checkpoint
    from torchrl_ctfde.planners import ORCAPlanner, TunedIFDSPolicy

    if name == "IFDS (fixed)":
        return PolicyMethod(FixedIFDSPolicy(), name=name, mode="ctfde")
    if name == "ORCA-3D":
        return ORCAPlanner()
    if name in _LEARNED:
        return load_actor_checkpoint(_CHECKPOINTS / f"{_LEARNED[name]}.pt", name=name)
    margin = row_args["ifds_margin"] if name == "IFDS (tuned, margin)" else 0.0
    tuned = TunedIFDSPolicy.load(_RESULTS / "tuned_ifds" / (f"u{n_uavs}_v{V}" + (f"_m{margin:g}" if margin else "") + ".json"))
    # the cell's cache is the one the table tuned: its tuning instances and planner
    first = row_args["tune_seed"]
    assert tuned.scores["seeds"] == list(range(first, first + row_args["tune_instances"]))
    assert tuned.scores.get("ifds_margin", 0.0) == margin
    return PolicyMethod(tuned, name=name, mode="ctfde", policy_scenario={"ifds_margin": margin} if margin else None)


@pytest.mark.parametrize("table", ["table1", "table2"])
def test_committed_table_rows_replay_with_this_code(table):
    """A few committed instance rows of each table, flown again, give the committed numbers."""
    import json

    row_args = json.loads((_RESULTS / f"{table}_instances.json").read_text())  # the table's row-shaping arguments
    rows = [r for r in read_csv(_RESULTS / f"{table}_instances.csv") if r["method"] in _REPLAYED and not r["error"]]
    assert rows, f"{table}_instances.csv has none of {_REPLAYED}"
    size = min(int(r["n_uavs"]) for r in rows)
    picked = {}
    for r in rows:  # the first instance of each method in the smallest swarm, at V15
        if int(r["n_uavs"]) == size and int(r["V"]) == 15:
            picked.setdefault(r["method"], r)
    assert set(picked) == set(_REPLAYED), sorted(picked)
    for name, r in picked.items():
        method = _table_method(name, size, 15, row_args)
        spec = InstanceSpec(n_uavs=size, change_interval=15, seed=int(r["seed"]), max_steps=row_args["max_steps"])
        got = evaluate_instance(method, spec, name=name)
        assert got["error"] == "", got["error"]
        for key in ("steps", "collisions", "success"):
            assert got[key] == pytest.approx(float(r[key]), abs=1e-6), (name, key)
        assert got["return"] == pytest.approx(float(r["return"]), abs=1e-3), name


def test_policy_method_flies_its_policy_scenario_fields_on_the_instance():
    from torchrl_ctfde.envs import ScenarioConfig

    spec = InstanceSpec(n_uavs=3, change_interval=5, seed=7, max_steps=40, scenario=ScenarioConfig(rho_o=0.6))
    method = PolicyMethod(FixedIFDSPolicy(), mode="ctfde", policy_scenario={"ifds_margin": 0.2})
    env = method.make_env(spec)
    assert env.scenario.ifds_margin == 0.2 and env.scenario.rho_o == 0.6  # the policy's field, the instance's scene
    plain = PolicyMethod(FixedIFDSPolicy(), mode="ctfde")
    assert plain.make_env(spec).scenario.ifds_margin == 0.0
    # the margin changes the flight (the planner's spheres), same instance otherwise
    with_margin, without = evaluate_instance(method, spec), evaluate_instance(plain, spec)
    assert with_margin["error"] == without["error"] == ""
    assert with_margin["path_length"] != pytest.approx(without["path_length"], abs=1e-6)
    with pytest.raises(ValueError, match="policy_scenario may set only"):
        PolicyMethod(FixedIFDSPolicy(), policy_scenario={"rho_o": 0.6})
    with pytest.raises(ValueError, match="ifds_margin"):  # ScenarioConfig's range check, before the flight
        PolicyMethod(FixedIFDSPolicy(), mode="ctfde", policy_scenario={"ifds_margin": 0.7}).make_env(spec)


def test_tables_residual_search_checkpoint_and_preset_share_one_ifds_margin():
    """The committed tables' margin rows, the committed searched actor and ``experiment=residual_search`` plan alike."""
    import json

    from torchrl_ctfde.evaluation import load_actor_checkpoint
    from torchrl_ctfde.training import load_train_config

    preset = load_train_config("algo=ifds_residual_search", "experiment=residual_search").env.scenario.ifds_margin
    actor = load_actor_checkpoint(_CHECKPOINTS / "ifds_residual_search.pt").spec.scenario.ifds_margin
    tables = {json.loads((_RESULTS / f"{t}_instances.json").read_text())["ifds_margin"]
              for t in ("table1", "table2", "table2_u12")}
    assert preset == actor == 0.15 and tables == {0.15}


_SCENE = dict(
    start=torch.tensor([[-4.0, -1.0, 2.0], [-4.0, 0.0, 2.0], [-4.0, 1.0, 2.0]]),
    goal=torch.tensor([[4.0, -1.0, 2.0], [4.0, 0.0, 2.0], [4.0, 1.0, 2.0]]),
    hazard_position=torch.tensor([[0.0, 0.5, 2.0], [1.0, -0.5, 2.5]]),
)


def _mean_field_env(num_envs=2):
    from torchrl_ctfde.envs.make import make_uav_env

    return make_uav_env(num_envs=num_envs, n_uavs=3, n_targets=1, n_hazards=(2, 5), max_steps=20, seed=0)


def test_scripted_scene_goes_through_a_mean_field_transformed_env():
    env = _mean_field_env()
    width = env.observation_spec["agents", "observation"].shape[-1]
    assert width == 2 * env.base_env.observation_spec["agents", "observation"].shape[-1] + 1  # 65 at 6 UAVs, 5 hazards
    td = reset_scene(env, **_SCENE)
    assert td["agents", "observation"].shape == (2, 3, width)
    torch.testing.assert_close(td["agents", "position"], _SCENE["start"].expand(2, 3, 3))
    # the extended observation of the scene equals the transform applied to the scene's base observation
    base = env.base_env
    raw = reset_scene(base, **_SCENE)
    torch.testing.assert_close(td["agents", "observation"], env.transform._call(raw.clone())["agents", "observation"])
    torch.testing.assert_close(td["hazards", "position"][:, :2], _SCENE["hazard_position"].expand(2, 2, 3))
    assert td["hazards", "mask"][:, :2].all() and not td["hazards", "mask"][:, 2:].any()


def test_scripted_scene_goes_through_a_collector_reset():
    from torchrl.collectors import Collector
    from torchrl_ctfde.planners import FixedIFDSPolicy as Fixed

    env = _mean_field_env()
    width = env.observation_spec["agents", "observation"].shape[-1]
    collector = Collector(env, Fixed(), frames_per_batch=4, total_frames=4)
    from tensordict import TensorDict

    keys = UAVPathfindingEnv.SCENE_KEYS
    scene = TensorDict({keys[k]: v.expand(2, *v.shape).clone() for k, v in _SCENE.items()}, batch_size=[2])
    collector.reset(tensordict=scene, set_state=True)
    batch = next(iter(collector))
    collector.shutdown()
    assert batch["agents", "observation"].shape[-1] == width
    torch.testing.assert_close(batch["agents", "position"][:, 0], _SCENE["start"].expand(2, 3, 3))


def test_scripted_scene_partial_reset_leaves_other_envs():
    env = UAVPathfindingEnv(num_envs=2, n_uavs=3, n_targets=1, seed=0)
    first = env.reset()
    keys = UAVPathfindingEnv.SCENE_KEYS
    # as a collector does: the current tensordict, env 1 marked for reset and given its scene
    td = first.clone()
    td["_reset"] = torch.tensor([[False], [True]])
    td[keys["start"]][1] = _SCENE["start"]
    td[keys["position"]][1] = _SCENE["start"]  # a carried tensordict holds the old position and velocity too
    td[keys["velocity"]][1] = 0.0
    td[keys["goal"]][1] = _SCENE["goal"]
    td[keys["hazard_position"]][1] = 0.0
    td[keys["hazard_position"]][1, :2] = _SCENE["hazard_position"]
    td[keys["hazard_mask"]][1] = False
    td[keys["hazard_mask"]][1, :2] = True
    out = env.reset(td, set_state=True)
    torch.testing.assert_close(out["agents", "position"][0], first["agents", "position"][0])
    torch.testing.assert_close(out["agents", "position"][1], _SCENE["start"])
    torch.testing.assert_close(out["hazards", "position"][1, :2], _SCENE["hazard_position"])
    torch.testing.assert_close(out["hazards", "position"][0], first["hazards", "position"][0])
    # the env's own state moved for env 1 only
    nxt = env.step(out.set(("agents", "action"), torch.full((2, 3, 3), 1.5)))["next"]
    assert (nxt["agents", "position"][1] - _SCENE["start"]).norm(dim=-1).max() < 0.2
    assert (nxt["agents", "position"][0] - first["agents", "position"][0]).norm(dim=-1).max() < 0.2


def test_scripted_scene_bad_entries_name_the_field():
    from tensordict import TensorDict

    env = UAVPathfindingEnv(num_envs=1, n_uavs=3, n_targets=1, seed=0)
    with pytest.raises(ValueError, match="scene 'goal' must have shape \\(1, 3, 3\\)"):
        reset_scene(env, start=_SCENE["start"], goal=torch.zeros(2, 3))
    with pytest.raises(ValueError, match="needs 'goal'"):
        reset_scene(env, start=_SCENE["start"], goal=None)
    with pytest.raises(ValueError, match="needs 'start'"):
        env.reset(TensorDict({("agents", "goal"): _SCENE["goal"].unsqueeze(0)}, [1]), set_state=True)
    with pytest.raises(ValueError, match="scene 'start' must be finite"):
        reset_scene(env, start=torch.full((3, 3), float("nan")), goal=_SCENE["goal"])
    assert not hasattr(env, "set_instance")


def test_scripted_instance_spec_on_a_mean_field_policy_is_flown_not_recorded_as_error():
    from torchrl_ctfde.policy_spec import MeanFieldSpec, PolicySpec

    spec = PolicySpec(observation_dim=65, num_cells=(8,), mode="ctfde", mean_field=MeanFieldSpec(radius=2.0))
    method = PolicyMethod(spec.make_actor(), name="mf", spec=spec)
    spec = InstanceSpec(n_uavs=3, n_targets=1, change_interval=5, seed=0, max_steps=10, instance=dict(_SCENE))
    row = evaluate_instance(method, spec, raise_errors=True)
    assert row["error"] == "" and row["steps"] == 10


def test_evaluate_instance_raise_errors_reraises():
    def broken(td):
        raise RuntimeError("boom")

    spec = InstanceSpec(n_uavs=2, change_interval=5, seed=0, max_steps=5)
    assert "boom" in evaluate_instance(broken, spec)["error"]
    with pytest.raises(RuntimeError, match="boom"):
        evaluate_instance(broken, spec, raise_errors=True)


def test_benchmark_scripts_import_only_public_names_that_exist():
    """Every name a benchmark imports exists, and none is private (read from the source, not imported).

    A renamed library function fails here, not at the next person's run; a benchmark uses the
    library's and the other benchmarks' public names only.
    """
    import ast
    import importlib
    import importlib.util

    scripts = {p.stem: ast.parse(p.read_text(), str(p)) for p in sorted((ROOT / "benchmarks").glob("*.py"))}
    assert {"learning", "main_job", "provenance", "table1"} <= set(scripts)
    defined = {stem: {n.name for n in tree.body if isinstance(n, (ast.FunctionDef, ast.ClassDef))}
               | {t.id for n in tree.body if isinstance(n, (ast.Assign, ast.AnnAssign))
                  for t in (n.targets if isinstance(n, ast.Assign) else [n.target]) if isinstance(t, ast.Name)}
               for stem, tree in scripts.items()}
    bad = []
    for stem, tree in scripts.items():
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                bad += [f"{stem}: import {a.name}" for a in node.names if a.name.split(".")[0] == "torchrl_ctfde"
                        and importlib.util.find_spec(a.name) is None]
            if not isinstance(node, ast.ImportFrom) or not node.module:
                continue
            for a in node.names:
                if node.module in scripts:
                    ok = a.name in defined[node.module]
                elif node.module.split(".")[0] == "torchrl_ctfde":
                    ok = (hasattr(importlib.import_module(node.module), a.name)
                          or importlib.util.find_spec(f"{node.module}.{a.name}") is not None)
                else:
                    continue
                if not ok or a.name.startswith("_"):
                    bad.append(f"{stem}: from {node.module} import {a.name}")
    assert not bad, bad


def test_readme_main_job_composes_to_the_planner_guided_learner():
    """The README's main job (``benchmarks/main_job.py`` reads its command there) is a valid config of the learner."""
    from torchrl_ctfde.training import load_train_config

    first = (ROOT / "README.md").read_text().split("```bash\n", 1)[1].split("```", 1)[0]
    line = next(x for x in first.splitlines() if "python examples/ctfde_mpc.py" in x)
    cfg = load_train_config(*line.split("python examples/ctfde_mpc.py", 1)[1].split("#", 1)[0].split())
    assert cfg.algo.trainer == "lookahead_distillation" and cfg.algo.neighbours >= 1
