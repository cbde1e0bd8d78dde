"""The proximity shield of a residual actor: numerics, the actor, its spec and config, its deployment."""
import itertools

import pytest
import torch
from tensordict import TensorDict

from torchrl_ctfde.config import register_configs
from torchrl_ctfde.deploy import SwarmRuntime, UAVRuntime, export_policy, make_checkpoint
from torchrl_ctfde.modules import ProximityShield, make_actor
from torchrl_ctfde.modules.actor_critic import unshielded
from torchrl_ctfde.modules.shield import nearest_neighbour_distance, proximity_fallback
from torchrl_ctfde.policy_spec import MeanFieldSpec, PolicySpec, make_policy_env
from torchrl_ctfde.training import load_train_config
from torchrl_ctfde.training.residual_search import PopulationActor

CENTER = (0.825, 3.0, 3.0)
OBS = 2 * (12 + 4 * 5) + 1

pytestmark = pytest.mark.usefixtures("one_thread")


def _brute_nearest(position):
    """Nearest other UAV per UAV by a loop over every pair (the reference)."""
    *batch, n, _ = position.shape
    flat = position.reshape(-1, n, 3)
    out = torch.full((flat.shape[0], n), float("inf"))
    for b, i, j in itertools.product(range(flat.shape[0]), range(n), range(n)):
        if i != j:
            out[b, i] = min(out[b, i], float((flat[b, i] - flat[b, j]).norm()))
    return out.reshape(*batch, n)


def test_nearest_neighbour_distance_matches_a_loop_over_pairs():
    g = torch.Generator().manual_seed(0)
    p = torch.rand(3, 2, 7, 3, generator=g) * 4.0
    p[0, 0, 1] = p[0, 0, 0]  # coincident UAVs: distance 0, finite
    got = nearest_neighbour_distance(p)
    torch.testing.assert_close(got, _brute_nearest(p), rtol=0, atol=1e-5)
    assert float(got[0, 0, 0]) == 0.0
    assert torch.isinf(nearest_neighbour_distance(torch.zeros(4, 1, 3))).all()  # a lone UAV has no neighbour
    assert nearest_neighbour_distance(torch.zeros(4, 0, 3)).shape == (4, 0)


def test_proximity_fallback_replaces_exactly_the_uavs_within_radius():
    g = torch.Generator().manual_seed(1)
    p = torch.rand(5, 6, 3, generator=g) * 3.0
    action = torch.rand(5, 6, 3, generator=g) * 2.9 + 0.1
    fallback = torch.tensor(CENTER)
    out = proximity_fallback(action, p, 0.8, fallback)
    near = _brute_nearest(p) < 0.8
    assert 0 < int(near.sum()) < near.numel()  # the scene has both kinds
    assert torch.equal(out[near], fallback.expand(int(near.sum()), 3))
    assert torch.equal(out[~near], action[~near])
    with pytest.raises(ValueError, match="radius must be > 0"):
        ProximityShield(CENTER, 0.0)


def test_shielded_actor_flies_its_center_near_other_uavs_and_its_residual_elsewhere():
    torch.manual_seed(0)
    spec = PolicySpec(observation_dim=OBS, num_cells=(), mean_field=MeanFieldSpec(radius=2.0), action_center=CENTER,
                      shield_radius=0.8)
    env = make_policy_env(spec, num_envs=8, n_uavs=6, seed=4)
    actor = spec.make_actor()
    with torch.no_grad():
        actor[0].module[-1].weight.normal_(0.0, 1.0)
    bare = unshielded(actor)
    assert actor.in_keys == [("agents", "observation"), ("agents", "position")]
    assert bare.in_keys == [("agents", "observation")]
    td, shielded_steps = env.reset(), 0
    flat = torch.nn.utils.parameters_to_vector(actor[0].parameters()).detach().expand(2, -1)
    for _ in range(40):
        with torch.no_grad():
            free = bare(td.clone())["agents", "action"]
            td = actor(td)
            population = PopulationActor(actor, flat)(td.clone())["agents", "action"]
        action = td["agents", "action"]
        near = nearest_neighbour_distance(td["agents", "position"]) < 0.8
        assert torch.equal(action[near], torch.tensor(CENTER).expand(int(near.sum()), 3))
        assert torch.equal(action[~near], free[~near])
        torch.testing.assert_close(population, action, rtol=0, atol=1e-6)  # the search flies the same actor
        shielded_steps += int(near.any())
        td = env.step(td)["next"]
    assert shielded_steps > 0
    assert float((free - torch.tensor(CENTER)).abs().max()) > 0.05  # the residual does move elsewhere


def test_spec_and_config_carry_and_check_the_shield_radius():
    spec = PolicySpec(observation_dim=OBS, num_cells=(), mean_field=MeanFieldSpec(radius=2.0), action_center=CENTER,
                      shield_radius=0.8)
    config = spec.to_config()
    assert config["shield_radius"] == 0.8 and PolicySpec.from_config(config) == spec
    del config["shield_radius"]  # a file written before the shield: no shield
    assert PolicySpec.from_config(config).shield_radius == 0.0
    with pytest.raises(ValueError, match="shield_radius must be 0 unless action_center"):
        PolicySpec(observation_dim=OBS, num_cells=(), mean_field=MeanFieldSpec(radius=2.0), shield_radius=0.8)
    with pytest.raises(ValueError, match=r"shield_radius must be in \[0, 2\]"):
        PolicySpec(observation_dim=OBS, num_cells=(), mean_field=MeanFieldSpec(radius=2.0), action_center=CENTER,
                   shield_radius=2.5)
    with pytest.raises(ValueError, match="needs action_center"):
        make_actor(OBS, num_cells=[], shield_radius=0.8)
    register_configs()
    cfg = load_train_config("algo=ifds_residual_search", "model.actor_center=[0.825,3.0,3.0]",
                            "model.shield_radius=0.8")
    assert cfg.model.shield_radius == 0.8
    for bad, match in (
        (["algo=ctfde_mpc", "model.shield_radius=0.8"], "model.shield_radius must be 0 unless algo.trainer=residual_search"),
        (["algo=ctfde_mpc", "model.actor_head=residual", "model.actor_center=[0.825,3.0,3.0]",
          "model.shield_radius=0.8"], "model.shield_radius must be 0 unless algo.trainer=residual_search"),
        (["algo=ifds_residual_search", "model.actor_center=[0.825,3.0,3.0]", "model.shield_radius=2.5"],
         r"model.shield_radius must be <= env.scenario.d_nei \(2"),
        (["algo=ifds_residual_search", "model.shield_radius=-1"], "model.shield_radius must be >= 0"),
    ):
        with pytest.raises(ValueError, match=match):
            load_train_config(*bad)


def test_runtimes_apply_the_shield_as_the_actor_does(tmp_path):
    """An exported shielded actor: the swarm and the per-UAV runtimes act as the TensorDict actor."""
    torch.manual_seed(3)
    actor = make_actor(OBS, num_cells=[], action_center=CENTER, shield_radius=0.8)
    with torch.no_grad():
        actor[0].module[-1].weight.normal_(0.0, 1.0)
    ckpt = make_checkpoint(actor, observation_dim=OBS, num_cells=[], mean_field={"radius": 2.0}, scenario={},
                           action_center=list(CENTER), shield_radius=0.8)
    swarm = SwarmRuntime.load(export_policy(ckpt, tmp_path / "shielded.pt2"))
    eager = SwarmRuntime.from_checkpoint(ckpt)
    uav = UAVRuntime(swarm)
    env = make_policy_env(PolicySpec.from_config(ckpt["config"]), num_envs=1, n_uavs=8, seed=2)
    td = env.reset()
    near_seen = 0
    for _ in range(30):
        a = td["agents"]
        p, v, start, goal = a["position"][0], a["velocity"][0], a["start"][0], a["goal"][0]
        hz, mask = td["hazards", "position"][0], td["hazards", "mask"][0, :, 0]
        with torch.no_grad():
            td = actor(td)
        expected = td["agents", "action"][0]
        for rt in (swarm, eager):
            torch.testing.assert_close(rt.act(p, v, start, goal, hz, mask).action, expected, rtol=0, atol=1e-6)
        messages = torch.stack([uav.observe(p[j], start[j], goal[j], v[j], hz, mask) for j in range(8)])
        for i in range(8):
            others = torch.arange(8) != i
            mine = uav.act(p[i], v[i], start[i], goal[i], p[others], v[others], messages[others], hz, mask,
                           swarm_size=8)
            torch.testing.assert_close(mine.action, expected[i], rtol=0, atol=1e-6)
        near_seen += int((nearest_neighbour_distance(p) < 0.8).sum())
        td = env.step(td)["next"]
    assert near_seen > 0  # the shield did act in the flown steps
    probe = TensorDict({("agents", "observation"): torch.zeros(2, OBS)}, batch_size=[2])
    assert unshielded(actor)(probe)["agents", "action"].shape == (2, 3)
