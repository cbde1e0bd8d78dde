"""Tests of the residual actor head and of the IFDS residual search (``algo=ifds_residual_search``)."""
import csv
import json
import math
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from torchrl_ctfde.envs import UAVPathfindingEnv
from torchrl_ctfde.evaluation import episode_summary, load_actor_checkpoint, reset_instances
from torchrl_ctfde.modules import make_actor
from torchrl_ctfde.modules.actor_critic import ResidualHead, start_actor_at
from torchrl_ctfde.policy_spec import PolicySpec
from torchrl_ctfde.training import CHECKPOINT, build_components, build_env, load_train_config, train
from torchrl_ctfde.training.residual_search import (
    PopulationActor,
    cem_refit,
    recombination_weights,
    sample_population,
)

ROOT = Path(__file__).resolve().parents[1]
TUNED = (0.825, 3.0, 3.0)
# seconds: the smoke experiment, four candidates of two instances each, a short horizon
SEARCH = ["algo=ifds_residual_search", "experiment=smoke", "model.actor_cells=[]", "search.population=4",
          "search.elite=2", "search.instances=2", "search.generations=3", "model.actor_center=[0.825,3.0,3.0]",
          "logger.eval_every=1"]


def test_residual_head_flies_its_center_exactly_and_stays_in_box_and_radius():
    torch.manual_seed(0)
    head = ResidualHead(TUNED, 0.75, 0.1, 3.0)
    assert head(torch.zeros(5, 3)).tolist() == [list(torch.tensor(TUNED).tolist())] * 5  # bounds included
    a = head(10 * torch.randn(1000, 3))
    assert a.min() >= 0.1 and a.max() <= 3.0
    assert ((a - torch.tensor(TUNED)).abs() <= 0.75 + 1e-6).all()
    ref = torch.clamp(torch.tensor(TUNED) + 0.75 * torch.tanh(torch.ones(1, 3)), 0.1, 3.0)
    torch.testing.assert_close(head(torch.ones(1, 3)), ref)


def test_residual_actor_starts_at_center_and_round_trips_through_policy_spec(tmp_path):
    torch.manual_seed(0)
    env = UAVPathfindingEnv(num_envs=3, n_uavs=6, seed=0)
    actor = make_actor(env.observation_dim, num_cells=[], action_center=TUNED, residual_scale=0.5)
    a = actor(env.reset())["agents", "action"]
    # the small output layer: within 1% of the box of the center at the start
    assert ((a - torch.tensor(TUNED)).abs() < 0.03).all()
    spec = PolicySpec(observation_dim=env.observation_dim, num_cells=(), action_center=TUNED, residual_scale=0.5)
    again = PolicySpec.from_config(spec.to_config())
    assert again == spec and again.action_center == TUNED
    rebuilt = again.make_actor()
    rebuilt.load_state_dict(actor.state_dict())
    td = env.reset()
    torch.testing.assert_close(rebuilt(td.clone())["agents", "action"], actor(td.clone())["agents", "action"])
    assert PolicySpec.from_config({"observation_dim": 32, "num_cells": [8]}).action_center is None  # older files
    with pytest.raises(ValueError, match="start_actor_at needs an actor with a tanh"):
        start_actor_at(actor, TUNED)


@pytest.mark.parametrize("kwargs, message", [
    ({"action_center": (0.0, 1.0, 1.0)}, "action_center"),
    ({"action_center": (1.0, 1.0)}, "action_center"),
    ({"action_center": TUNED, "residual_scale": 0.0}, "residual_scale"),
])
def test_policy_spec_refuses_a_bad_residual(kwargs, message):
    with pytest.raises(ValueError, match=message):
        PolicySpec(observation_dim=32, **kwargs)


@pytest.mark.parametrize("override, message", [
    ("search.elite=40", "search.elite"),
    ("search.sigma_init=0", "search.sigma_init"),
    ("search.weights=rank", "search.weights"),
    ("algo.trainer=es", "algo.trainer"),
    ("model.actor_center=[1.0,1.0,1.0]", "model.actor_center"),  # without the residual head
    ("model.actor_residual_scale=-1", "model.actor_residual_scale"),
])
def test_search_and_residual_configs_refuse_bad_values_naming_the_key(override, message):
    with pytest.raises(Exception, match=message.replace(".", r"\.")):
        load_train_config(override)


def test_cem_refit_against_brute_force():
    torch.manual_seed(0)
    cand, score = torch.randn(16, 5), torch.randn(16)
    mu, std, order = cem_refit(cand, score, 4, 0.02)
    best = sorted(range(16), key=lambda i: -float(score[i]))[:4]
    assert order[:4].tolist() == best
    torch.testing.assert_close(mu, cand[best].mean(0))
    torch.testing.assert_close(std, cand[best].std(0).clamp(min=0.02))
    _, std1, _ = cem_refit(cand, score, 1, 0.3)
    assert (std1 == 0.3).all()


def test_log_weighted_refit_against_brute_force():
    torch.manual_seed(1)
    cand, score = torch.randn(16, 5), torch.randn(16)
    mu, std, order = cem_refit(cand, score, 8, 0.02, weights="log")
    best = sorted(range(16), key=lambda i: -float(score[i]))[:8]
    raw = [math.log(8.5) - math.log(i + 1) for i in range(8)]  # CMA-ES's weights, by hand
    w = [x / sum(raw) for x in raw]
    ref_mu = sum(wi * cand[b] for wi, b in zip(w, best))
    ref_var = sum(wi * (cand[b] - ref_mu) ** 2 for wi, b in zip(w, best)) / (1 - sum(wi ** 2 for wi in w))
    torch.testing.assert_close(recombination_weights(8, "log"), torch.tensor(w))
    torch.testing.assert_close(mu, ref_mu)
    torch.testing.assert_close(std, ref_var.sqrt().clamp(min=0.02))
    # equal weights through the weighted formula are the plain method's mean and sample std
    eq = recombination_weights(4, "equal").unsqueeze(-1)
    top = cand[order[:4]]
    torch.testing.assert_close(((eq * (top - top.mean(0)) ** 2).sum(0) / (1 - (eq ** 2).sum())).sqrt(), top.std(0))
    with pytest.raises(ValueError, match="kind must be 'equal' or 'log'"):
        recombination_weights(4, "rank")


def test_mirrored_population_pairs_its_noise_and_keeps_the_mean_first():
    torch.manual_seed(2)
    mu, std = torch.randn(6), torch.rand(6) + 0.1
    for population in (2, 5, 16):
        cand = sample_population(mu, std, population, mirrored=True)
        pairs = (population - 1) // 2
        assert cand.shape == (population, 6) and torch.equal(cand[0], mu)
        torch.testing.assert_close(cand[1:1 + pairs] - mu, -(cand[1 + pairs:1 + 2 * pairs] - mu))
        assert len({tuple(c.tolist()) for c in cand}) == population  # all distinct
    plain = sample_population(mu, std, 16)
    assert torch.equal(plain[0], mu) and not torch.allclose(plain[1:8] - mu, -(plain[8:15] - mu))


def test_population_actor_matches_each_candidate_flown_alone():
    torch.manual_seed(0)
    env = UAVPathfindingEnv(num_envs=6, n_uavs=4, seed=0)
    actor = make_actor(env.observation_dim, num_cells=[8], action_center=TUNED)
    params = list(actor[0].module.parameters())
    flat = torch.randn(3, sum(p.numel() for p in params))
    td = env.reset()
    got = PopulationActor(actor, flat)(td.clone())["agents", "action"]  # env e flies candidate e // 2
    for p in range(3):
        torch.nn.utils.vector_to_parameters(flat[p].clone(), params)
        want = actor(td[2 * p: 2 * p + 2].clone())["agents", "action"]
        torch.testing.assert_close(got[2 * p: 2 * p + 2], want)


def test_episode_summary_on_step_sees_every_step_and_the_flying_mask():
    env = UAVPathfindingEnv(num_envs=3, n_uavs=4, seed=0, max_steps=30)
    from torchrl_ctfde.planners import FixedIFDSPolicy

    seen = []
    out = episode_summary(env, FixedIFDSPolicy(), tensordict=reset_instances(env, [1, 2, 3]),
                          on_step=lambda td, flying: seen.append((td["next", "done"].reshape(-1).clone(), flying.clone())))
    flying = torch.stack([f for _, f in seen]).sum(0)
    assert torch.equal(flying.float(), out["steps"])  # an env flies every step until its episode ends
    assert all(bool(f.any()) for _, f in seen)


def _steps(path):
    return [int(float(r[0])) for r in csv.reader(open(path)) if r]


def test_search_run_writes_a_loadable_actor_and_resumes_without_gaps(tmp_path):
    cfg = load_train_config(*SEARCH)
    final = train(cfg, tmp_path / "run", seed=0)
    run = tmp_path / "run"
    assert final["iterations"] == 3 and final["frames"] > 0
    state = torch.load(run / CHECKPOINT, weights_only=False)
    assert state["iteration"] == 3 and state["complete"] and set(state["components"]) == {"mu", "std", "generation"}
    method = load_actor_checkpoint(run / "actor.pt")
    assert method.spec.action_center == TUNED and method.spec.num_cells == ()
    # the saved mean flies like the search's own actor
    mu = state["components"]["mu"]
    actor = method.spec.make_actor()
    actor.load_state_dict(torch.load(run / "actor_final.pt", weights_only=False)["actor"])
    torch.testing.assert_close(torch.nn.utils.parameters_to_vector(actor[0].module.parameters()).detach(), mu)
    # resume with more generations: continues at generation 3, logs each step once
    cfg = load_train_config(*SEARCH, "search.generations=5")
    again = train(cfg, run, seed=0)
    assert again["iterations"] == 5
    steps = _steps(run / "scalars/search/mean_score.csv")
    assert len(steps) == 5 and steps == sorted(set(steps))


def test_search_stops_cleanly_on_sigterm_and_resumes(tmp_path):
    overrides = [*SEARCH, "search.generations=40"]
    proc = subprocess.Popen([sys.executable, str(ROOT / "examples" / "ctfde_mpc.py"), f"hydra.run.dir={tmp_path}",
                             *overrides], cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    ckpt = tmp_path / "seed_0" / CHECKPOINT
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None and not ckpt.exists():
        time.sleep(0.2)
    assert proc.poll() is None, proc.communicate()[1][-2000:]
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err[-2000:]
    assert "resume=" in err
    state = torch.load(ckpt, weights_only=False)
    k = state["iteration"]
    assert 1 <= k < 40 and not state["complete"]
    assert _steps(tmp_path / "seed_0/scalars/search/mean_score.csv")[-1] == state["frames"]
    res = subprocess.run([sys.executable, str(ROOT / "examples" / "ctfde_mpc.py"), f"hydra.run.dir={tmp_path}",
                          *[o for o in overrides if not o.startswith("search.generations")], f"search.generations={k + 1}",
                          f"resume={tmp_path}"], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    steps = _steps(tmp_path / "seed_0/scalars/search/mean_score.csv")
    assert len(steps) == k + 1 and steps == sorted(set(steps))


def test_search_builds_no_critic_and_saves_no_critic_state(tmp_path):
    cfg = load_train_config(*SEARCH)
    train(cfg, tmp_path / "run", seed=0)
    state = torch.load(tmp_path / "run" / CHECKPOINT, weights_only=False)
    assert set(state["components"]) == {"mu", "std", "generation"}
    assert not (tmp_path / "run" / "scalars" / "loss").exists()
    assert len(_steps(tmp_path / "run/scalars/search/mean_score.csv")) == 3
    with pytest.raises(ValueError, match="trains no critic"):
        build_components(cfg, build_env(cfg.env, cfg.algo))


def test_search_defaults_to_a_linear_residual_actor_around_the_runs_tuned_constant(tmp_path):
    cfg = load_train_config("algo=ifds_residual_search", "experiment=smoke", "model.actor_cells=null",
                            "search.population=2", "search.elite=1", "search.instances=1", "search.generations=1",
                            "logger.plots=false")
    train(cfg, tmp_path, seed=0)
    tuned = json.loads((tmp_path / "tuned_ifds.json").read_text())["action"]
    spec = load_actor_checkpoint(tmp_path / "actor.pt").spec
    assert spec.num_cells == () and spec.action_center == tuple(tuned) and spec.name == "ifds_residual_search"
    # the run's config is saved as given: nothing rewrote it while the run went on
    saved = (tmp_path / "config.yaml").read_text()
    assert "actor_center: null" in saved and "actor_head: null" in saved
