"""The neighbour-set layout deployed: one actor file flies the same actions in the env, the runtimes,
the exported policy and the ground station, at every swarm size.

The file is written as training writes it (``{"actor": state_dict, "config": PolicySpec.to_config()}``)
with ``neighbours=4`` and seeded weights spread so that the actions range over the box and depend on
the neighbour set and the path share. On seeded episodes at U6 and U12 (the same file) the env's
actor (``make_policy_env`` + ``load_actor_checkpoint``), the eager and the exported
``SwarmRuntime``, one ``UAVRuntime`` per UAV and a ``GroundStation`` fed the episode's frames give
the same actions and commands to 1e-5, with the path lengths each runtime counts itself.
"""
import json
import subprocess
import sys

import pytest
import torch

from torchrl_ctfde.deploy import SwarmRuntime, UAVRuntime, build_actor, compile_decision, export_policy
from torchrl_ctfde.deploy.closed_loop import run_closed_loop
from torchrl_ctfde.deploy.serve import GroundStation
from torchrl_ctfde.envs.uav_env import ACTION_HIGH, ACTION_LOW
from torchrl_ctfde.evaluation import load_actor_checkpoint
from torchrl_ctfde.policy_spec import PolicySpec, make_policy_env

K = 4
ATOL = 1e-5

pytestmark = pytest.mark.usefixtures("one_thread")


def _spread(actor, spread=2.0, seed=0):
    """Seeded weights over the whole net (the untrained head's 1e-2 output layer would fly the box's mid-point)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for layer in actor.modules():
            if isinstance(layer, torch.nn.Linear):
                layer.weight.copy_(torch.randn(layer.weight.shape, generator=g) * spread / layer.in_features ** 0.5)
                layer.bias.copy_(torch.randn(layer.bias.shape, generator=g) * 0.1)


@pytest.fixture(scope="module")
def actor_file(tmp_path_factory):
    spec = PolicySpec(observation_dim=32, num_cells=(64, 64), mode="ctfde", name="neighbour_set", neighbours=K)
    actor = spec.make_actor()
    _spread(actor)
    path = tmp_path_factory.mktemp("neighbours") / "actor.pt"
    torch.save({"actor": actor.state_dict(), "config": spec.to_config()}, path)
    return path, export_policy(path, path.with_suffix(".pt2"))


class _Recording(GroundStation):
    """A ground station that keeps its last decision (the actions are not in the reply)."""

    def _decide(self, *args, **kwargs):
        self.decision = super()._decide(*args, **kwargs)
        return self.decision


def _assert_spread_over_the_box(actions, fraction=0.1):
    actions = actions.reshape(-1, 3)
    spread = actions.max(0).values - actions.min(0).values
    assert bool((spread > fraction * (ACTION_HIGH - ACTION_LOW)).all()), spread


@pytest.mark.parametrize("n_uavs, seed", [(6, 3), (12, 5)])
def test_one_file_flies_the_same_actions_everywhere(actor_file, n_uavs, seed):
    path, exported = actor_file
    method = load_actor_checkpoint(path)
    assert method.spec.neighbours == K
    eager, program = SwarmRuntime.from_checkpoint(path), SwarmRuntime.load(exported)
    uavs = [UAVRuntime(program) for _ in range(n_uavs)]  # each counts its own path
    station = _Recording(program)
    ids = [f"uav{i}" for i in range(n_uavs)]
    env = make_policy_env(method.spec, num_envs=1, n_uavs=n_uavs, n_targets=4, change_interval=5, seed=seed)
    td = env.reset()
    flown, sets, shares = [], 0, 0.0
    for k in range(30):
        agents = td["agents"]
        pos, vel, reached = agents["position"][0], agents["velocity"][0], agents["info", "reached"][0, :, 0]
        hz, hz_mask = td["hazards", "position"][0], td["hazards", "mask"][0, :, 0]
        args = (pos, vel, agents["start"][0], agents["goal"][0], hz, hz_mask)
        decisions = [rt.act(*args, parked=reached) for rt in (eager, program)]
        frame = {"frame": k, "uavs": {i: {"position": p, "velocity": v} for i, p, v in
                                      zip(ids, pos.tolist(), vel.tolist())},
                 "hazards": [{"position": h, "radius": env.base_env.scenario.rho_o} for h in hz[hz_mask].tolist()]}
        if k == 0:
            frame["targets"] = dict(zip(ids, agents["goal"][0].tolist()))
        reply = station.handle_line(json.dumps(frame))
        assert reply["ok"], reply["errors"]
        with torch.no_grad():
            td = method.policy(td)
        action = td["agents", "action"][0]
        out = env.step(td)
        nxt = out["next", "agents", "position"][0]
        for d in decisions:
            torch.testing.assert_close(d.neighbour_set, td["agents", "neighbour_set"][0], rtol=0, atol=ATOL)
            torch.testing.assert_close(d.path_share, td["agents", "path_share"][0], rtol=0, atol=ATOL)
            torch.testing.assert_close(d.action, action, rtol=0, atol=ATOL)
            torch.testing.assert_close(d.command, nxt, rtol=0, atol=ATOL)
        torch.testing.assert_close(station.decision.action[:n_uavs], action, rtol=0, atol=ATOL)
        commands = torch.tensor([reply["commands"][i]["position"] for i in ids])
        torch.testing.assert_close(commands, nxt, rtol=0, atol=ATOL)
        for i, uav in enumerate(uavs):
            others = torch.arange(n_uavs) != i
            mine = uav.act(pos[i], vel[i], args[2][i], args[3][i], pos[others], vel[others], None, hz, hz_mask,
                           parked=bool(reached[i]))
            torch.testing.assert_close(mine.action, action[i], rtol=0, atol=ATOL)
            torch.testing.assert_close(mine.command, nxt[i], rtol=0, atol=ATOL)
        flown.append(action)
        sets += int(td["agents", "neighbour_set"][..., -1].sum())
        shares = float(td["agents", "path_share"].max())
        td = out["next"]
    _assert_spread_over_the_box(torch.stack(flown))
    assert sets > 0 and shares > 0.05  # the set and the share were there to read

    # ... and the actor reads them: without them its actions differ
    obs, nset, share = (td["agents", key] for key in ("observation", "neighbour_set", "path_share"))
    net = method.policy.net
    with torch.no_grad():
        moved_by_set = (net(obs, nset, share) - net(obs, torch.zeros_like(nset), share)).abs().max()
        moved_by_share = (net(obs, nset, share) - net(obs, nset, share + 0.5)).abs().max()
    assert float(moved_by_set) > 1e-2 and float(moved_by_share) > 1e-2


def test_the_exported_set_policy_loads_with_torch_alone(actor_file):
    code = (
        "import sys, json\n"
        "for name in ('torchrl', 'tensordict', 'torchrl_ctfde', 'hydra'):\n"
        "    sys.modules[name] = None\n"
        "import torch\n"
        "extra = {'ctfde_policy.json': ''}\n"
        f"m = torch.export.load({str(actor_file[1])!r}, extra_files=extra).module()\n"
        "cfg = json.loads(extra['ctfde_policy.json'])\n"
        "k = cfg['neighbours']\n"
        "a = m(torch.zeros(5, cfg['observation_dim']), torch.zeros(5, k, 7), torch.zeros(5, 1))\n"
        "print(tuple(a.shape), k)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == f"(5, 3) {K}"


def test_an_actor_file_of_another_layout_is_refused_before_work(actor_file, tmp_path):
    path, _ = actor_file
    ckpt = torch.load(path, weights_only=False)
    flat_spec = PolicySpec(observation_dim=32, num_cells=(64, 64))
    flat = {"actor": flat_spec.make_actor().state_dict(), "config": ckpt["config"]}  # set config, flat weights
    sets = {"actor": ckpt["actor"], "config": flat_spec.to_config()}  # flat config, set weights
    wider = {"actor": ckpt["actor"], "config": {**ckpt["config"], "observation_dim": 65,
                                                 "mean_field": {"radius": 2.0}}}
    for i, (bad, layouts) in enumerate([
        (flat, ("flat observation layout (32 features)", "neighbour-set observation layout (32 features, the 4")),
        (sets, ("neighbour-set observation layout (32 features", "flat observation layout (32 features)")),
        (wider, ("neighbour-set observation layout (32 features", "neighbour-set observation layout (65 features")),
    ]):
        torch.save(bad, tmp_path / f"{i}.pt")
        for load in (lambda: load_actor_checkpoint(tmp_path / f"{i}.pt"), lambda: build_actor(bad),
                     lambda: export_policy(bad, tmp_path / "never.pt2")):
            with pytest.raises(ValueError, match="an observation layout this actor file does not match") as err:
                load()
            found, wanted = layouts
            assert str(err.value).index(found) < str(err.value).index("but its config gives") < str(err.value).rindex(
                wanted)
    assert not (tmp_path / "never.pt2").exists()


def test_the_swarm_runtime_counts_the_path_and_resets(actor_file):
    rt = SwarmRuntime.load(actor_file[1])
    p = torch.tensor([[[-4.0, 0.0, 2.0], [-4.0, 1.0, 2.0]], [[-4.0, -2.0, 2.0], [-3.0, -2.0, 2.0]]])  # 2 swarms
    v, goal = torch.zeros_like(p), p + torch.tensor([8.0, 0.0, 0.0])
    assert float(rt.act(p, v, p, goal).path_share.abs().max()) == 0.0  # the first call: nothing flown
    step = torch.tensor([0.3, 0.4, 0.0])  # 0.5 m
    share = rt.act(p + step, v, p, goal).path_share
    torch.testing.assert_close(share, torch.full_like(share, 0.5 / rt.scenario.le_total))
    rt.reset(torch.tensor([False, True]))  # swarm 1 starts a new episode
    share = rt.act(p + 2 * step, v, p, goal).path_share[..., 0]
    torch.testing.assert_close(share, torch.tensor([[1.0, 1.0], [0.0, 0.0]]) / rt.scenario.le_total)
    given = rt.act(p, v, p, goal, path_length=torch.full((2, 2), 3.0)).path_share  # used, the count left alone
    torch.testing.assert_close(given, torch.full_like(given, 3.0 / rt.scenario.le_total))
    share = rt.act(p + 2 * step, v, p, goal).path_share[..., 0]  # no move since the last counted call
    torch.testing.assert_close(share, torch.tensor([[1.0, 1.0], [0.0, 0.0]]) / rt.scenario.le_total)
    with pytest.raises(ValueError, match=r"call reset\(\) for a new swarm, or pass path_length"):
        rt.act(p[0], v[0], p[0], goal[0])
    with pytest.raises(ValueError, match="path_length must have shape"):
        rt.act(p, v, p, goal, path_length=torch.zeros(2))
    with pytest.raises(ValueError, match="path_length must be finite and >= 0"):
        rt.act(p, v, p, goal, path_length=torch.full((2, 2), -1.0))
    with pytest.raises(ValueError, match="reads the neighbour-set layout"):
        rt.policy(torch.zeros(2, 32))
    rt.reset()
    assert float(rt.act(p[0], v[0], p[0], goal[0]).path_share.abs().max()) == 0.0


def test_the_station_counts_each_uavs_path_from_its_fixes(actor_file):
    station = GroundStation(SwarmRuntime.load(actor_file[1]))
    le = station.runtime.scenario.le_total
    targets = {"cf1": [4.0, 0.0, 2.0], "cf2": [4.0, 1.0, 2.0]}

    def frame(k, uavs, **extra):
        reply = station.handle_line(json.dumps({"frame": k, "uavs": uavs, "hazards": [], **extra}))
        return reply

    assert frame(0, {"cf1": [-4.0, 0.0, 2.0], "cf2": [-4.0, 1.0, 2.0]}, targets=targets)["ok"]
    frame(1, {"cf1": [-3.7, 0.4, 2.0], "cf2": [-4.0, 1.0, 2.0]})  # cf1 flew 0.5 m
    assert station.path_length == {"cf1": pytest.approx(0.5), "cf2": 0.0}
    frame(2, {"cf1": [-3.7, 0.4, 2.0]})  # cf2 lost: held, its path unchanged
    frame(3, {"cf1": [-3.7, 0.4, 2.0], "cf2": [-4.0, 2.0, 2.0]})  # back 1 m further
    assert station.path_length == {"cf1": pytest.approx(0.5), "cf2": pytest.approx(1.0)}
    before = json.loads(json.dumps(station.snapshot()))
    refused = frame(4, {"cf1": [-3.0, 0.4, 2.0]}, targets={"cf1": [99.0, 0.0, 2.0]})  # outside the arena
    assert not refused["ok"] and json.loads(json.dumps(station.snapshot())) == before
    frame(5, {"cf1": [-3.4, 0.0, 2.0], "cf2": [-4.0, 2.0, 2.0]}, targets={"cf1": [4.0, -1.0, 2.0]})  # a new leg
    assert station.path_length == {"cf1": 0.0, "cf2": pytest.approx(1.0)}
    # the share the station plans with is its count over Le_total
    rows = station.runtime.act(torch.tensor([[-3.4, 0.0, 2.0], [-4.0, 2.0, 2.0]]), torch.zeros(2, 3),
                               torch.zeros(2, 3), torch.zeros(2, 3), path_length=torch.tensor([0.0, 1.0]))
    torch.testing.assert_close(rows.path_share[:, 0], torch.tensor([0.0, 1.0 / le]))


def test_the_closed_loop_flies_the_set_policy(actor_file):
    rt = SwarmRuntime.load(actor_file[1])
    res = run_closed_loop(lambda: GroundStation(rt), seeds=[0, 1], n_uavs=6, n_targets=4, max_steps=40)
    assert res.summary()["frame_errors"] == 0 and res.steps == [40, 40]


@pytest.mark.slow  # compiles for ~2 min: python -m pytest -m slow
def test_the_compiled_decision_of_a_set_policy_matches_eager(actor_file, tmp_path):
    eager = SwarmRuntime.load(actor_file[1])
    aot = SwarmRuntime.load(actor_file[1], decision=compile_decision(actor_file[1], tmp_path / "decision.pt2"))
    g = torch.Generator().manual_seed(2)
    for n, k in ((1, 1), (3, 1), (5, 2), (12, 5), (48, 9)):  # 3: fewer UAVs than slots; 1: served eagerly
        p = torch.rand(n, 3, generator=g) * 4 - 2
        v = torch.randn(n, 3, generator=g) * 0.3
        hz = torch.rand(k, 3, generator=g) * 6 - 3
        flown = torch.rand(n, generator=g) * 30
        a = eager.act(p, v, p - 1, p + 2, hz, path_length=flown)
        b = aot.act(p, v, p - 1, p + 2, hz, path_length=flown)
        torch.testing.assert_close(b.command, a.command, rtol=0, atol=1e-5)
        torch.testing.assert_close(b.action, a.action, rtol=0, atol=1e-5)
        torch.testing.assert_close(b.neighbour_set, a.neighbour_set, rtol=0, atol=1e-5)
