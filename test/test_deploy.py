"""torchrl_ctfde.deploy: export, runtimes against the env, the serve loop, the closed loop."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import CatTensors, Compose

from torchrl_ctfde.deploy import (
    SwarmRuntime,
    UAVRuntime,
    build_actor,
    compile_decision,
    export_policy,
    load_exported_policy,
    make_checkpoint,
    policy_config,
)
from torchrl_ctfde.deploy.closed_loop import run_closed_loop
from torchrl_ctfde.deploy.serve import GroundStation
from torchrl_ctfde.envs.planning import swarm_ifds_command
from torchrl_ctfde.envs.uav_env import ACTION_HIGH, ACTION_LOW, UAVPathfindingEnv
from torchrl_ctfde.modules.actor_critic import make_actor
from torchrl_ctfde.policy_spec import PolicySpec, make_policy_env
from torchrl_ctfde.transforms.mean_field import MeanFieldTransform

N_SLOTS = 5
MEAN_FIELD = {"radius": 2.5}
OBS_MF = 2 * (12 + 4 * N_SLOTS) + 1
OBS_PLAIN = 12 + 4 * N_SLOTS
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


pytestmark = pytest.mark.usefixtures("one_thread")


def _spread_weights(actor, spread):
    """Redraws the actor's weights so that its actions cover the box, not only its mid-point (where
    make_actor's small output layer puts an untrained actor)."""
    with torch.no_grad():
        for layer in actor.modules():
            if isinstance(layer, torch.nn.Linear):
                layer.weight.normal_(0.0, spread / layer.in_features ** 0.5)
                layer.bias.normal_(0.0, 0.1)


def _checkpoint(mean_field, seed=0, num_cells=(64, 64), mode="ctfde", spread=2.0):
    torch.manual_seed(seed)
    dim = OBS_MF if mean_field is not None else OBS_PLAIN
    actor = make_actor(dim, num_cells=num_cells)
    if spread is not None:
        _spread_weights(actor, spread)
    return make_checkpoint(actor, observation_dim=dim, num_cells=list(num_cells), mean_field=mean_field,
                           scenario={}, mode=mode)


def _actor_file(path, seed=0):
    """A CTFDE mean-field actor file as training writes it, ``{"actor": state_dict, "config": spec.to_config()}``,
    with the shipped ``ctfde.pt``'s mean field and a seeded actor whose actions vary from state to state."""
    spec = PolicySpec(observation_dim=OBS_MF, num_cells=(64, 64), mode="ctfde", name="varying",
                      mean_field={"radius": 2.0, "weighting": "inverse_distance", "normalize_count": 4.0})
    torch.manual_seed(seed)
    actor = make_actor(spec.observation_dim, num_cells=spec.num_cells)
    _spread_weights(actor, 2.0)
    torch.save({"actor": actor.state_dict(), "config": spec.to_config()}, path)
    return path


def _assert_spread_over_the_box(actions, fraction=0.1):
    """Each action component ranges over more than ``fraction`` of the box: a comparison of these actions is not
    one of a constant."""
    actions = actions.reshape(-1, 3)
    assert bool(((actions.max(0).values - actions.min(0).values) > fraction * (ACTION_HIGH - ACTION_LOW)).all()), (
        actions.min(0).values, actions.max(0).values)


@pytest.fixture(scope="module")
def policy_file(tmp_path_factory):
    torch.set_num_threads(1)
    ckpt = _checkpoint(MEAN_FIELD)
    path = tmp_path_factory.mktemp("policy") / "policy.pt2"
    export_policy(ckpt, path)
    return ckpt, path


# ---------------------------------------------------------------------- export
def test_exported_actions_equal_checkpoint(policy_file, tmp_path):
    ckpt, path = policy_file
    actor, _ = build_actor(ckpt)
    policy = load_exported_policy(path)
    assert policy.config == policy_config(ckpt["config"])
    g = torch.Generator().manual_seed(1)
    for n in (1, 3, 12, 48):
        obs = torch.randn(n, OBS_MF, generator=g) * 3
        td = TensorDict({("agents", "observation"): obs}, batch_size=[n])
        expected = actor(td)["agents", "action"]
        got = policy.actor(obs)
        assert torch.equal(got, expected)
        assert bool((got >= 0.1).all() and (got <= 3.0).all())
    assert float(got.std()) > 0.3  # the test actor's actions spread over the box
    # a checkpoint file, as training writes it, exports the same program
    ckpt_path = tmp_path / "ckpt.pt"
    torch.save(ckpt, ckpt_path)
    again = load_exported_policy(export_policy(ckpt_path, tmp_path / "again.pt2"))
    obs = torch.randn(5, OBS_MF, generator=g)
    assert torch.equal(again.actor(obs), policy.actor(obs))


def test_residual_actor_exports_with_its_head(tmp_path):
    """A residual actor (``action_center``, what ``search=cem`` trains) exports and acts as its checkpoint."""
    torch.manual_seed(0)
    center = [0.825, 3.0, 3.0]
    actor = make_actor(OBS_MF, num_cells=[], action_center=center)
    with torch.no_grad():
        actor[0].module[-1].weight.normal_(0.0, 1.0)
    ckpt = make_checkpoint(actor, observation_dim=OBS_MF, num_cells=[], mean_field=MEAN_FIELD, scenario={},
                           action_center=center)
    rebuilt, config = build_actor(ckpt)
    assert config["action_center"] == center
    policy = load_exported_policy(export_policy(ckpt, tmp_path / "residual.pt2"))
    obs = torch.randn(64, OBS_MF, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        expected = actor(TensorDict({("agents", "observation"): obs}, batch_size=[64]))["agents", "action"]
    torch.testing.assert_close(policy.actor(obs), expected, rtol=0, atol=0)
    assert float((expected[:, 0] - 0.825).abs().max()) > 0.1  # the residual moves the action off its center
    assert float(expected.max()) <= 3.0 and float((expected[:, 1:] == 3.0).float().mean()) > 0.2  # clamped to the box


@pytest.mark.parametrize("name", sorted(p.stem for p in (Path(REPO) / "checkpoints").glob("*.pt")))
def test_every_committed_checkpoint_exports_and_acts_as_in_the_tables(name, tmp_path):
    """The tables' actors deploy: each file exports, and the exported actor gives the actor's actions.

    Some shipped actors are close to constant, so the comparison is made meaningful by
    test_actor_file_with_varying_actions_exports_and_acts_as_in_the_tables; this test checks the files themselves.
    """
    from torchrl_ctfde.evaluation import load_actor_checkpoint

    path = Path(REPO) / "checkpoints" / f"{name}.pt"
    method = load_actor_checkpoint(path, name=name)
    runtime = SwarmRuntime.load(export_policy(path, tmp_path / f"{name}.pt2"))
    gen = torch.Generator().manual_seed(0)
    obs = torch.randn(6, runtime.observation_dim, generator=gen)
    spread = torch.arange(6.0).unsqueeze(-1) * torch.tensor([3.0, 0.0, 0.0])  # apart: no shield acts
    td = TensorDict({("agents", "observation"): obs, ("agents", "position"): spread}, batch_size=[6])
    inputs = (obs,)
    if method.spec.neighbours:  # the neighbour-set layout: the set (some slots present) and the path share
        k = method.spec.neighbours
        neighbours = torch.cat([torch.randn(6, k, 6, generator=gen), (torch.rand(6, k, 1, generator=gen) < 0.6).float()], -1)
        share = torch.rand(6, 1, generator=gen)
        td.set(("agents", "neighbour_set"), neighbours)
        td.set(("agents", "path_share"), share)
        inputs = (obs, neighbours, share)
    with torch.no_grad():
        expected = method.policy(td)["agents", "action"]
    torch.testing.assert_close(runtime.policy(*inputs), expected, rtol=0, atol=1e-6)


def test_actor_file_with_varying_actions_exports_and_acts_as_in_the_tables(tmp_path):
    """An actor file as training writes it deploys: on random observations and on the states of the env the
    tables fly it in, the exported actor's actions and the runtime's commands are the tables' ones."""
    from torchrl_ctfde.evaluation import load_actor_checkpoint

    path = _actor_file(tmp_path / "actor.pt")
    method = load_actor_checkpoint(path)
    runtime = SwarmRuntime.load(export_policy(path, tmp_path / "actor.pt2"))
    obs = torch.randn(64, runtime.observation_dim, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        expected = method.policy(TensorDict({("agents", "observation"): obs}, batch_size=[64]))["agents", "action"]
    _assert_spread_over_the_box(expected)
    torch.testing.assert_close(runtime.policy(obs), expected, rtol=0, atol=1e-6)

    env = make_policy_env(method.spec, num_envs=2, n_uavs=6, n_targets=4, change_interval=5, seed=3)
    td = env.reset()
    flown = []
    for _ in range(20):
        agents = td["agents"]
        decision = runtime.act(
            agents["position"], agents["velocity"], agents["start"], agents["goal"],
            td["hazards", "position"], td["hazards", "mask"][..., 0], parked=agents["info", "reached"][..., 0],
        )
        with torch.no_grad():
            td = method.policy(td)
        torch.testing.assert_close(decision.observation, td["agents", "observation"], rtol=0, atol=1e-6)
        torch.testing.assert_close(decision.action, td["agents", "action"], rtol=0, atol=1e-6)
        out = env.step(td)
        torch.testing.assert_close(decision.command, out["next", "agents", "position"], rtol=0, atol=1e-6)
        flown.append(td["agents", "action"])
        td = out["next"]
    _assert_spread_over_the_box(torch.stack(flown))


def test_exported_file_loads_with_torch_alone(policy_file):
    _, path = policy_file
    code = (
        "import sys, json\n"
        "for name in ('torchrl', 'tensordict', 'torchrl_ctfde', 'hydra'):\n"
        "    sys.modules[name] = None\n"  # any import of them now fails
        "import torch\n"
        "extra = {'ctfde_policy.json': ''}\n"
        f"m = torch.export.load({str(path)!r}, extra_files=extra).module()\n"
        "cfg = json.loads(extra['ctfde_policy.json'])\n"
        "a = m(torch.zeros(4, cfg['observation_dim']))\n"
        "print(tuple(a.shape), cfg['mean_field']['radius'])\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "(4, 3) 2.5"


@pytest.mark.parametrize(
    "change, match",
    [
        (lambda c: c.pop("actor"), "missing 'actor'"),
        (lambda c: c["config"].pop("num_cells"), "missing 'num_cells'"),
        (lambda c: c["config"].update(observation_dim=OBS_MF + 1), "observation_dim"),
        (lambda c: c["config"].update(mean_field={"radius": 2.0, "bogus": 1}), "unknown keys"),
        (lambda c: c["config"].update(num_cells=[32, 32]), "does not fit make_actor"),
        (lambda c: c["config"].update(scenario={"rho_u": -1.0}), "rho_u"),
    ],
)
def test_bad_checkpoint_names_the_field(change, match):
    ckpt = _checkpoint(MEAN_FIELD)
    change(ckpt)
    with pytest.raises(ValueError, match=match):
        export_policy(ckpt, "/nonexistent/never-written.pt2")


# ---------------------------------------------------------------------- runtimes vs env
@pytest.mark.parametrize("mode, mean_field", [("ctfde", MEAN_FIELD), ("ctpde", None)])
def test_swarm_runtime_commands_equal_env_next_position(policy_file, tmp_path, mode, mean_field):
    ckpt = policy_file[0] if mean_field is not None else _checkpoint(None, mode=mode)
    path = policy_file[1] if mean_field is not None else export_policy(ckpt, tmp_path / "plain.pt2")
    runtime = SwarmRuntime.load(path)  # the exported actor
    actor, _ = build_actor(ckpt)  # the checkpoint's actor drives the env
    transform = None
    if mean_field is not None:  # the extended observation: the transform's out-key appended by CatTensors
        obs_key, mf_key = ("agents", "observation"), ("agents", "mean_field_observation")
        transform = Compose(MeanFieldTransform(**mean_field), CatTensors([obs_key, mf_key], out_key=obs_key, sort=False))
    env = UAVPathfindingEnv(num_envs=3, n_uavs=6, n_targets=4, change_interval=5, mode=mode, seed=3)
    td = env.reset()
    moved = 0.0
    for _ in range(25):
        agents = td["agents"]
        decision = runtime.act(
            agents["position"], agents["velocity"], agents["start"], agents["goal"],
            td["hazards", "position"], td["hazards", "mask"][..., 0], parked=agents["info", "reached"][..., 0],
        )
        if transform is not None:
            td = transform(td)
        torch.testing.assert_close(decision.observation, td["agents", "observation"], rtol=0, atol=0)
        with torch.no_grad():
            td = actor(td)
        torch.testing.assert_close(decision.action, td["agents", "action"], rtol=0, atol=0)
        out = env.step(td)
        nxt = out["next", "agents", "position"]
        torch.testing.assert_close(decision.command, nxt, rtol=0, atol=1e-6)
        moved += float((nxt - agents["position"]).norm(dim=-1).sum())
        td = out["next"]
    assert moved > 1.0  # the swarms did fly


def test_runtime_plans_with_the_checkpoints_ifds_margin(tmp_path):
    """A policy trained with an IFDS margin is served with it: the runtime's commands are the env's
    next positions under that margin (and differ from the same actor's without one)."""
    from torchrl_ctfde.envs import ScenarioConfig

    ckpt = _checkpoint(None)
    ckpt["config"]["scenario"] = {"ifds_margin": 0.1}
    runtime = SwarmRuntime.load(export_policy(ckpt, tmp_path / "margin.pt2"))
    assert runtime.scenario.ifds_margin == 0.1
    actor, _ = build_actor(ckpt)
    env = UAVPathfindingEnv(num_envs=3, n_uavs=6, n_targets=4, change_interval=5, mode="ctfde", seed=3,
                            scenario=ScenarioConfig(ifds_margin=0.1))
    td = env.reset()
    moved_apart = 0.0
    for _ in range(20):
        agents = td["agents"]
        args = (agents["position"], agents["velocity"], agents["start"], agents["goal"],
                td["hazards", "position"], td["hazards", "mask"][..., 0])
        decision = runtime.act(*args, parked=agents["info", "reached"][..., 0])
        with torch.no_grad():
            td = actor(td)
        out = env.step(td)
        torch.testing.assert_close(decision.command, out["next", "agents", "position"], rtol=0, atol=1e-6)
        plain, _, _ = swarm_ifds_command(ScenarioConfig(), agents["position"], agents["velocity"], agents["goal"],
                                         td["agents", "action"], *args[4:], parked=agents["info", "reached"][..., 0])
        moved_apart = max(moved_apart, float((plain - decision.command).norm(dim=-1).max()))
        td = out["next"]
    assert moved_apart > 1e-3  # the margin changed some command


def test_uav_runtime_equals_swarm_runtime(policy_file):
    swarm = SwarmRuntime.load(policy_file[1])
    uav = UAVRuntime(swarm)
    g = torch.Generator().manual_seed(5)
    n = 9
    # a tight cluster and stragglers: some UAVs have neighbours, some none
    p = torch.rand(n, 3, generator=g) * torch.tensor([6.0, 6.0, 2.0]) + torch.tensor([-3.0, -3.0, 1.0])
    v = torch.randn(n, 3, generator=g) * 0.5
    start = p - 0.5
    goal = p + torch.tensor([4.0, 0.5, 0.0])
    hz = torch.rand(4, 3, generator=g) * torch.tensor([6.0, 6.0, 2.0]) + torch.tensor([-3.0, -3.0, 1.0])
    mask = torch.tensor([True, True, False, True])
    ref = swarm.act(p, v, start, goal, hz, mask)
    messages = torch.stack([uav.observe(p[j], start[j], goal[j], v[j], hz, mask) for j in range(n)])
    had_neighbours = 0
    for i in range(n):
        others = torch.arange(n) != i
        # every UAV's message is heard; the runtime keeps those within range, like the env
        mine = uav.act(p[i], v[i], start[i], goal[i], p[others], v[others], messages[others], hz, mask, swarm_size=n)
        torch.testing.assert_close(mine.observation, ref.observation[i], rtol=0, atol=1e-6)
        torch.testing.assert_close(mine.command, ref.command[i], rtol=0, atol=1e-6)
        had_neighbours += bool(((p[others] - p[i]).norm(dim=-1) < swarm.scenario.d_nei).any())
    assert 0 < had_neighbours < n


def test_runtime_errors_name_the_field(policy_file):
    rt = SwarmRuntime.load(policy_file[1])
    p = torch.zeros(2, 3)
    bad = p.clone()
    bad[1, 2] = float("nan")
    with pytest.raises(ValueError, match="position must be finite"):
        rt.act(bad, p, p, p + 1)
    with pytest.raises(ValueError, match="velocity must have the shape of position"):
        rt.act(p, torch.zeros(3, 3), p, p + 1)
    with pytest.raises(ValueError, match="hazard_radius"):
        rt.act(p, p, p, p + 1, torch.zeros(1, 3), hazard_radius=5.0)


# ---------------------------------------------------------------------- serve
def _frame(k, uavs, hazards=None, targets=None, **extra):
    f = {"frame": k, "t": round(0.1 * k, 6), "uavs": uavs}
    if hazards is not None:
        f["hazards"] = hazards
    if targets is not None:
        f["targets"] = targets
    f.update(extra)
    return json.dumps(f)


TARGETS = {"cf1": [4.0, -1.0, 2.0], "cf2": [4.0, 1.0, 2.0], "cf3": [4.0, 3.0, 2.0]}
HAZARDS = [{"position": [0.0, 0.0, 2.0], "radius": 0.5}]


def _script():
    pos = {"cf1": [-4.0, -1.0, 2.0], "cf2": [-4.0, 1.0, 2.0], "cf3": [-4.0, 3.0, 2.0]}
    lines = [
        _frame(0, pos, HAZARDS, TARGETS),
        _frame(1, pos),
        "{this is not json",
        _frame(3, {"cf1": pos["cf1"], "cf2": pos["cf2"]}),  # cf3 missing
        _frame(4, {**pos, "cf2": [float("nan"), 1.0, 2.0]}),  # a NaN literal
        _frame(5, {**pos, "cf3": [40.0, 3.0, 2.0]}),  # out of bounds
        _frame(6, {**pos, "cf9": [-2.0, -4.0, 2.0]}),  # unknown id
        _frame(7, pos, hazards=[{"position": [0.0, "x", 2.0]}]),  # malformed hazard
        "",  # blank: not a frame
        "[1, 2, 3]",  # not an object
        _frame(10, {**pos, "cf1": {"position": [-4.0, -1.0]}}),  # short vector
        _frame(11, pos),
    ]
    return lines


def _check_replies(replies):
    by_frame = {r["frame"]: r for r in replies if r["frame"] is not None}
    assert by_frame[0]["ok"] and set(by_frame[0]["commands"]) == {"cf1", "cf2", "cf3"}
    assert all(c["mode"] == "plan" for c in by_frame[0]["commands"].values())
    assert replies[2]["frame"] is None and replies[2]["errors"][0].startswith("malformed JSON")
    assert all(c["mode"] == "hold" for c in replies[2]["commands"].values()) and len(replies[2]["commands"]) == 3
    r3 = by_frame[3]
    assert not r3["ok"] and "uavs.cf3 missing" in r3["errors"][0]
    hold = {"position": [-4.0, 3.0, 2.0], "velocity": [0.0, 0.0, 0.0], "yaw": 0.0, "mode": "hold"}
    assert r3["commands"]["cf3"] == hold
    assert r3["commands"]["cf1"]["mode"] == "plan"
    assert "uavs.cf2 is not finite" in by_frame[4]["errors"][0] and by_frame[4]["commands"]["cf2"]["mode"] == "hold"
    assert "uavs.cf3 position" in by_frame[5]["errors"][0] and "out of bounds" in by_frame[5]["errors"][0]
    assert by_frame[5]["commands"]["cf3"]["mode"] == "hold"
    assert "uavs.cf9 is an unknown id" in by_frame[6]["errors"][0] and "cf9" not in by_frame[6]["commands"]
    assert "hazards[0].position" in by_frame[7]["errors"][0]
    assert all(c["mode"] == "hold" for c in by_frame[7]["commands"].values())
    assert replies[8]["frame"] is None and "JSON object" in replies[8]["errors"][0]
    assert "uavs.cf1.position must be a list [x, y, z]" in by_frame[10]["errors"][0]
    last = by_frame[11]
    assert last["ok"] and all(c["mode"] == "plan" for c in last["commands"].values())


def test_serve_subprocess_answers_every_frame(policy_file):
    lines = _script()
    proc = subprocess.run(
        [sys.executable, "-m", "torchrl_ctfde.deploy.serve", "--policy", str(policy_file[1])],
        input="\n".join(lines) + "\n", capture_output=True, text=True, timeout=120, cwd=REPO,
    )
    assert proc.returncode == 0, proc.stderr
    replies = [json.loads(line) for line in proc.stdout.splitlines()]
    assert len(replies) == sum(1 for line in lines if line.strip())
    _check_replies(replies)


def test_station_commands_are_runtime_commands_and_hold_obstacles(policy_file):
    rt = SwarmRuntime.load(policy_file[1])
    station = GroundStation(rt)
    pos = {"cf1": [-1.0, 0.0, 2.0], "cf2": [-1.0, 0.6, 2.0]}
    targets = {"cf1": [3.0, 0.0, 2.0], "cf2": [3.0, 0.6, 2.0]}
    first = station.handle_line(_frame(0, pos, HAZARDS, targets))
    p = torch.tensor(list(pos.values()))
    ref = rt.act(p, torch.zeros_like(p), p, torch.tensor(list(targets.values())), torch.tensor([[0.0, 0.0, 2.0]]))
    for r, i in enumerate(pos):
        assert first["commands"][i]["position"] == pytest.approx(ref.command[r].tolist(), abs=1e-6)
    # cf2 vanishes: it holds, and cf1 still plans around its last position
    lost = station.handle_line(_frame(1, {"cf1": pos["cf1"]}))
    alone = GroundStation(rt).handle_line(_frame(0, {"cf1": pos["cf1"]}, HAZARDS, {"cf1": targets["cf1"]}))
    assert lost["commands"]["cf2"]["position"] == pos["cf2"]
    assert lost["commands"]["cf1"]["position"] != pytest.approx(alone["commands"]["cf1"]["position"], abs=1e-4)
    # a UAV inside its target area parks there (latched), as in the env
    station.handle_line(_frame(2, {"cf1": [2.8, 0.0, 2.0], "cf2": pos["cf2"]}))
    parked = station.handle_line(_frame(3, {"cf1": [2.0, 0.0, 2.0], "cf2": pos["cf2"]}))
    assert parked["commands"]["cf1"] == {"position": [2.0, 0.0, 2.0], "velocity": [0.0, 0.0, 0.0], "yaw": 0.0,
                                         "mode": "arrived"}


def test_per_hazard_radii_plan_each_hazard_at_its_own_size(policy_file):
    rt = SwarmRuntime.load(policy_file[1])
    # two UAVs 6 m apart, each next to its own hazard: a small one and a large one
    p = torch.tensor([[-3.0, 0.0, 2.0], [3.0, 0.0, 2.0]])
    goal = p + torch.tensor([3.0, 0.0, 0.0])
    hz = torch.tensor([[-2.0, 0.1, 2.0], [4.0, 0.1, 2.0]])
    mixed = rt.act(p, torch.zeros_like(p), p, goal, hz, hazard_radius=torch.tensor([0.3, 0.8]))
    for i, r in enumerate((0.3, 0.8)):
        same = rt.act(p, torch.zeros_like(p), p, goal, hz, hazard_radius=r)
        torch.testing.assert_close(mixed.command[i], same.command[i], rtol=0, atol=1e-6)
    assert not torch.allclose(mixed.command[0], rt.act(p, torch.zeros_like(p), p, goal, hz, hazard_radius=0.8).command[0])
    # one radius shared by every hazard is that number: the trained one keeps the compiled decision
    mask = torch.ones(2, dtype=torch.bool)
    assert rt.hazard_radii(torch.tensor([0.5, 0.5]), mask) == (rt.scenario_for(0.5), None)
    assert rt.hazard_radii(torch.tensor([0.3, 0.3], dtype=torch.float64), mask) == (rt.scenario_for(0.3), None)
    with pytest.raises(ValueError, match="hazard_radius must be a number or shaped like hazard_mask"):
        rt.act(p, torch.zeros_like(p), p, goal, hz, hazard_radius=torch.tensor([0.3, 0.4, 0.5]))
    with pytest.raises(ValueError, match="hazard_radius must be finite and > 0"):
        rt.act(p, torch.zeros_like(p), p, goal, hz, hazard_radius=torch.tensor([0.3, -1.0]))
    with pytest.raises(ValueError, match="does not fit the trained scenario"):
        rt.act(p, torch.zeros_like(p), p, goal, hz, hazard_radius=torch.tensor([0.3, 5.0]))
    # the ground station passes each hazard's radius through (cf2's goal, x = 6, is 1 m outside the
    # world box: a 1 m margin admits it)
    station = GroundStation(rt, margin=1.0)
    uavs = {"cf1": p[0].tolist(), "cf2": p[1].tolist()}
    hazards = [{"position": hz[0].tolist(), "radius": 0.3}, {"position": hz[1].tolist(), "radius": 0.8}]
    reply = station.handle_line(_frame(0, uavs, hazards, {"cf1": goal[0].tolist(), "cf2": goal[1].tolist()}))
    assert reply["ok"], reply["errors"]
    for r, i in enumerate(uavs):
        assert reply["commands"][i]["position"] == pytest.approx(mixed.command[r].tolist(), abs=1e-6)


def test_station_in_process_matches_script(policy_file):
    station = GroundStation(SwarmRuntime.load(policy_file[1]))
    replies = [station.handle_line(line) for line in _script() if line.strip()]
    _check_replies(replies)
    for r in replies:  # every reply is valid JSON (no NaN leaks out)
        json.loads(json.dumps(r, allow_nan=False))


# ---------------------------------------------------------------------- closed loop
@pytest.mark.parametrize("n_uavs, n_targets, seeds", [(3, 3, range(8)), (6, 4, range(4))])
def test_closed_loop_point_mass_reaches_targets_without_collisions(tmp_path, n_uavs, n_targets, seeds):
    # A random-weight actor (PyTorch's default init, the authors' 256-256 widths) acts close to
    # the middle of the action box, where the IFDS step (surface floor 0.4) keeps the swarm safe by
    # itself on these seeded instances: 3-5 hazards re-drawn every 15 steps, positions only in the
    # frames (velocities estimated by the station). Trained actors are checked once training exists.
    ckpt = _checkpoint(MEAN_FIELD, num_cells=(256, 256), spread=None)
    rt = SwarmRuntime.load(export_policy(ckpt, tmp_path / "p.pt2"))
    res = run_closed_loop(lambda: GroundStation(rt), seeds=seeds, n_uavs=n_uavs, n_targets=n_targets, max_steps=200)
    assert res.summary()["frame_errors"] == 0
    assert res.collisions == [0] * len(seeds)
    assert all(res.reached), res.steps
    assert max(res.steps) < 200


def test_closed_loop_counts_collisions():
    # the same loop with the hazard ignored (radius floor) must register contacts: the check can fail
    class Blind(GroundStation):
        def _decide(self, pos, vel, start, goal, parked, hazards):
            return super()._decide(pos, vel, start, goal, parked, [])

    rt = SwarmRuntime.from_checkpoint(_checkpoint(MEAN_FIELD))
    res = run_closed_loop(lambda: Blind(rt), seeds=[0, 1, 2, 3], n_uavs=3, n_hazards=5, change_interval=200,
                          max_steps=200)
    assert sum(res.collisions) > 0


class _Recording(GroundStation):
    """A ground station that keeps its last decision (the actions are not in the reply)."""

    def _decide(self, *args, **kwargs):
        self.decision = super()._decide(*args, **kwargs)
        return self.decision


@pytest.mark.parametrize("n_uavs, seed", [(6, 3), (12, 5)])
def test_station_flies_the_lookahead_as_the_env(n_uavs, seed):
    # the station, fed the episode's frames, picks the actions LookaheadIFDSPolicy picks in the env
    # (path lengths and arrival latches counted by the station itself) and commands its next positions
    from torchrl_ctfde.planners import LookaheadIFDSPolicy

    env = make_policy_env(PolicySpec(observation_dim=OBS_PLAIN), num_envs=1, n_uavs=n_uavs, n_targets=4,
                          change_interval=5, seed=seed)
    cfg = env.base_env.scenario
    policy = LookaheadIFDSPolicy(cfg, "ctfde", horizon=6)
    station = _Recording(SwarmRuntime.lookahead(cfg, horizon=6))
    ids = [f"uav{i}" for i in range(n_uavs)]
    td = env.reset()
    flown, redraws = [], 0
    for k in range(25):
        agents = td["agents"]
        hz, mask = td["hazards", "position"][0], td["hazards", "mask"][0, :, 0]
        frame = {"frame": k, "uavs": {i: {"position": p, "velocity": v} for i, p, v in
                                      zip(ids, agents["position"][0].tolist(), agents["velocity"][0].tolist())},
                 "hazards": [{"position": h, "radius": cfg.rho_o} for h in hz[mask].tolist()]}
        if k == 0:
            frame["targets"] = dict(zip(ids, agents["goal"][0].tolist()))
        reply = station.handle_line(json.dumps(frame))
        assert reply["ok"], reply["errors"]
        td = policy(td)
        out = env.step(td)
        nxt = out["next", "agents", "position"][0]
        torch.testing.assert_close(station.decision.action, td["agents", "action"][0], rtol=0, atol=1e-5)
        commands = torch.tensor([reply["commands"][i]["position"] for i in ids])
        torch.testing.assert_close(commands, nxt, rtol=0, atol=1e-5)
        flown.append(td["agents", "action"][0])
        redraws += bool((out["next", "hazards", "position"] != td["hazards", "position"]).any())
        td = out["next"]
    assert len({tuple(a) for a in torch.cat(flown).tolist()}) > 3 and redraws > 0  # a comparison of choices


def test_station_flies_the_compiled_lookahead_as_the_sparse_kernel():
    # the compiled dense rollouts choose the sparse kernel's actions, up to candidates whose scores
    # tie within float rounding, in a swarm whose hazard count changes (padded slots: no recompile)
    from torchrl_ctfde.planners import LookaheadIFDSPolicy

    env = make_policy_env(PolicySpec(observation_dim=OBS_PLAIN), num_envs=1, n_uavs=4, n_targets=3,
                          change_interval=3, seed=11)
    cfg = env.base_env.scenario
    sparse = LookaheadIFDSPolicy(cfg, "ctfde", horizon=2)
    runtime = SwarmRuntime.lookahead(cfg, horizon=2, compile=True)
    runtime.warmup(n_uavs=4)
    station = _Recording(runtime)
    ids = [f"uav{i}" for i in range(4)]
    td = env.reset()
    counts = set()
    for k in range(12):
        agents = td["agents"]
        hazards = td["hazards", "position"][0, : 1 + k % 3]  # 1 to 3 of the slots flown as present: one padded shape
        counts.add(len(hazards))
        frame = {"frame": k, "uavs": {i: {"position": p, "velocity": v} for i, p, v in
                                      zip(ids, agents["position"][0].tolist(), agents["velocity"][0].tolist())},
                 "hazards": [{"position": h, "radius": cfg.rho_o} for h in hazards.tolist()]}
        if k == 0:
            frame["targets"] = dict(zip(ids, agents["goal"][0].tolist()))
        reply = station.handle_line(json.dumps(frame))
        assert reply["ok"], reply["errors"]
        td["hazards", "mask"][0, :, 0] = False
        td["hazards", "position"][0, : len(hazards)] = hazards
        td["hazards", "mask"][0, : len(hazards), 0] = True
        score = sparse.scores(td)[0]
        chosen = (runtime.planner.actions.unsqueeze(0) == station.decision.action.unsqueeze(1)).all(-1).float().argmax(-1)
        best = score.max(-1).values
        assert bool((score.gather(-1, chosen.unsqueeze(-1)).squeeze(-1) >= best - 1e-4).all()), (k, score, chosen)
        td = env.step(sparse(td))["next"]
    assert len(counts) == 3


def test_closed_loop_point_mass_flies_the_lookahead():
    rt = SwarmRuntime.lookahead()
    res = run_closed_loop(lambda: GroundStation(rt), seeds=[0, 1], n_uavs=6, n_targets=4, max_steps=200)
    assert res.summary()["frame_errors"] == 0 and res.collisions == [0, 0] and all(res.reached), res.steps


@pytest.mark.slow  # compiles for ~2 min: python -m pytest -m slow
def test_compiled_runtimes_match_eager(policy_file, tmp_path):
    eager = SwarmRuntime.load(policy_file[1])
    compiled = SwarmRuntime.load(policy_file[1], compile=True)
    aot = SwarmRuntime.load(policy_file[1], decision=compile_decision(policy_file[1], tmp_path / "decision.pt2"))
    g = torch.Generator().manual_seed(2)
    for n, k in ((1, 1), (3, 2), (12, 5), (48, 9)):  # dynamic shapes: every size, one program
        p = torch.rand(n, 3, generator=g) * 6 - 3
        v = torch.randn(n, 3, generator=g) * 0.3
        hz = torch.rand(k, 3, generator=g) * 6 - 3
        a = eager.act(p, v, p - 1, p + 2, hz)
        for rt in (compiled, aot):
            b = rt.act(p, v, p - 1, p + 2, hz)
            torch.testing.assert_close(b.command, a.command, rtol=0, atol=1e-5)
            torch.testing.assert_close(b.action, a.action, rtol=0, atol=1e-5)
    other = _checkpoint(MEAN_FIELD, seed=9)
    with pytest.raises(ValueError, match="does not match this policy"):
        SwarmRuntime.load(export_policy(other, tmp_path / "other.pt2"), decision=tmp_path / "decision.pt2")
