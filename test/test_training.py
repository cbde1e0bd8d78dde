"""Tests of the training builders and of examples/ctfde_mpc.py (smoke runs, resume, bad overrides)."""
import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from torchrl_ctfde.config import EnvConfig, TrainConfig
from torchrl_ctfde.training import CHECKPOINT, build_components, build_env, variant_defaults

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ["experiment=smoke"]


def _run(*overrides, cwd, timeout=600):
    return subprocess.run(
        [sys.executable, str(ROOT / "examples" / "ctfde_mpc.py"), f"hydra.run.dir={cwd}", *overrides],
        capture_output=True, text=True, cwd=cwd, timeout=timeout,
    )


def _steps(csv_path):
    return [int(float(r[0])) for r in csv.reader(open(csv_path)) if r]


def _values(csv_path):
    return [float(r[1]) for r in csv.reader(open(csv_path)) if r]


@pytest.mark.parametrize("variant", ["ctpde", "ctfde", "ctfde_mpc", "dec_ddpg"])
def test_every_variant_smoke_run_writes_csvs_plot_checkpoint(tmp_path, variant):
    res = _run(f"algo={variant}", *SMOKE, cwd=tmp_path)
    assert res.returncode == 0, res.stderr[-3000:]
    run = tmp_path / "seed_0"
    for name in ["eval/return.csv", "eval/success.csv", "loss/value.csv", "loss/actor.csv", "train/sigma.csv"]:
        assert (run / "scalars" / name).stat().st_size > 0, name
    assert (run / "learning_curve.png").exists() and (run / CHECKPOINT).exists() and (run / "actor.pt").exists()
    if variant == "ctfde_mpc":
        assert (run / "world_model.png").exists()
        assert _steps(run / "scalars" / "train" / "horizon_mean.csv")
    state = torch.load(run / CHECKPOINT, weights_only=False)
    assert state["frames"] == 480 and state["iteration"] == 6
    # actor.pt is the actor of the best validation score, actor_final.pt the last one
    best, chosen = state["best"], torch.load(run / "actor.pt", weights_only=False)
    steps, values = zip(*[(int(float(r[0])), float(r[1])) for r in csv.reader(open(run / "scalars/eval/return.csv")) if r])
    collisions = [float(r[1]) for r in csv.reader(open(run / "scalars/eval/collisions.csv")) if r]
    scores = [v - 2.0 * c for v, c in zip(values, collisions)]
    assert best["frames"] == steps[scores.index(max(scores))] and best["score"] == pytest.approx(max(scores))
    assert chosen["config"]["frames"] == best["frames"]
    for k, v in best["actor"].items():
        torch.testing.assert_close(chosen["actor"][k], v)
    final = torch.load(run / "actor_final.pt", weights_only=False)
    assert final["config"]["frames"] == 480


def test_resume_after_kill_continues_at_saved_iteration(tmp_path):
    overrides = [*SMOKE, "collector.total_frames=1600", "checkpoint.interval_frames=160"]
    proc = subprocess.Popen(
        [sys.executable, str(ROOT / "examples" / "ctfde_mpc.py"), f"hydra.run.dir={tmp_path}", *overrides],
        cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
    )
    ckpt = tmp_path / "seed_0" / CHECKPOINT
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None:
        if ckpt.exists() and torch.load(ckpt, weights_only=False)["iteration"] >= 4:
            break
        time.sleep(0.5)
    assert proc.poll() is None, "the run ended before it could be killed"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    saved = torch.load(ckpt, weights_only=False)
    k, frames = saved["iteration"], saved["frames"]
    assert 4 <= k < 20 and frames == 80 * k
    assert saved["components"]["buffer"]["filled"].shape[0] == frames  # every collected frame is saved
    res = _run(*overrides, f"resume={tmp_path}", cwd=tmp_path)
    assert res.returncode == 0, res.stderr[-3000:]
    final = torch.load(ckpt, weights_only=False)
    assert final["iteration"] == 20 and final["frames"] == 1600
    steps = _steps(tmp_path / "seed_0" / "scalars" / "loss" / "value.csv")
    assert steps == sorted(set(steps)), "resumed run re-logged or lost iterations"
    assert steps[-1] == 1600


def test_components_state_dict_round_trip_keeps_buffer_and_networks():
    cfg = TrainConfig(env=EnvConfig(num_envs=2, max_steps=20), algo=variant_defaults("ctfde_mpc"))
    cfg.model.actor_cells = cfg.model.critic_cells = cfg.model.world_model_cells = [16]
    env = build_env(cfg.env, cfg.algo, seed=0)
    a = build_components(cfg, env)
    a.buffer.extend(env.rollout(10, a.policy).reshape(-1))
    b = build_components(cfg, env)
    b.load_state_dict(a.state_dict())
    assert len(b.buffer) == len(a.buffer) == 20
    torch.testing.assert_close(b.buffer[:]["agents", "observation"], a.buffer[:]["agents", "observation"])
    for (ka, va), (kb, vb) in zip(a.loss.state_dict().items(), b.loss.state_dict().items()):
        assert ka == kb
        torch.testing.assert_close(va, vb)
    td = env.reset()
    torch.testing.assert_close(a.actor(td.clone())["agents", "action"], b.actor(td.clone())["agents", "action"])


def _preactivation_after_update(penalty: float) -> tuple[float, float, dict]:
    from torchrl_ctfde.training.maddpg import gradient_updates as _update

    torch.manual_seed(0)
    cfg = TrainConfig(env=EnvConfig(num_envs=2, max_steps=20), algo=variant_defaults("ctfde"))
    cfg.model.actor_cells = cfg.model.critic_cells = [16]
    cfg.optim.batch_size, cfg.optim.updates_per_iteration = 16, 40
    cfg.optim.actor_lr, cfg.optim.critic_lr = 1e-2, 1e-9  # a frozen critic: only the penalty can move the actor off the corner
    cfg.optim.preactivation_penalty = penalty
    env = build_env(cfg.env, cfg.algo, seed=0)
    parts = build_components(cfg, env)
    with torch.no_grad():
        parts.actor[0].module[-1].bias.fill_(6.0)  # tanh(6): every action in the box's top corner
    with torch.no_grad():
        parts.buffer.extend(env.rollout(10, parts.actor).reshape(-1))
    head = parts.actor[0]

    def mean_square():
        with torch.no_grad():
            return head(parts.buffer[:].select(*head.in_keys)).get(head.out_keys[0]).pow(2).mean().item()

    before = mean_square()
    logs = _update(cfg, parts)
    return before, mean_square(), logs


def test_preactivation_penalty_pulls_a_saturated_actor_back():
    before, free, logs = _preactivation_after_update(0.0)
    assert "loss/actor_preactivation_sq" not in logs
    before_pen, penalised, logs = _preactivation_after_update(1.0)
    assert before_pen == pytest.approx(before)
    assert logs["loss/actor_preactivation_sq"] > 0
    assert penalised < 0.5 * before
    # the saturated tanh passes little gradient: the penalty moves the actor back much further
    assert penalised < 0.5 * free


def test_multi_process_collector_with_two_workers(tmp_path):
    res = _run("collector=multi", "collector.num_workers=2", *SMOKE, "collector.total_frames=240", cwd=tmp_path)
    assert res.returncode == 0, res.stderr[-3000:]
    assert torch.load(tmp_path / "seed_0" / CHECKPOINT, weights_only=False)["frames"] == 240


@pytest.mark.parametrize(
    "override,message",
    [
        ("algo.foo=1", "foo"),
        ("optim.actor_lr=-0.001", "optim.actor_lr"),
        ("env.n_uavs=0", "n_uavs"),
        ("algo=qmix", "qmix"),
        ("algo.eps1=1.5", "algo.eps1"),
        ("optim.preactivation_penalty=-1", "optim.preactivation_penalty"),
        ("collector.frames_per_batch=81", "collector.frames_per_batch"),
    ],
)
def test_bad_override_fails_before_work_naming_it(tmp_path, override, message):
    t0 = time.perf_counter()
    res = _run(*SMOKE, override, cwd=tmp_path)
    assert res.returncode != 0
    assert message in res.stderr + res.stdout
    assert not (tmp_path / "seed_0" / CHECKPOINT).exists()
    assert time.perf_counter() - t0 < 60


@pytest.mark.parametrize("share_params", [True, False])
def test_centralised_critic_gives_each_uav_its_own_value(share_params):
    """MADDPG's Q^i: two UAVs with different rewards on the same joint input end with different Q."""
    from torchrl_ctfde.modules import make_critic

    torch.manual_seed(0)
    obs_dim, n = 5, 2
    critic = make_critic(obs_dim, n, centralised=True, num_cells=[16], share_params=share_params)
    from tensordict import TensorDict

    td = TensorDict({("agents", "observation"): torch.randn(32, n, obs_dim),
                     ("agents", "action"): torch.rand(32, n, 3)}, batch_size=[32])
    target = torch.tensor([1.0, -1.0]).expand(32, n).unsqueeze(-1)  # UAV 0 is rewarded, UAV 1 punished
    optim = torch.optim.Adam(critic.parameters(), lr=1e-2)
    for _ in range(50):
        q = critic(td.clone())["agents", "state_action_value"]
        loss = (q - target).pow(2).mean()
        optim.zero_grad()
        loss.backward()
        optim.step()
    q = critic(td.clone())["agents", "state_action_value"].detach()
    gap = (q[:, 0] - q[:, 1]).mean().item()
    assert gap > 1.5  # agent-centric input (shared network) or one network per UAV
    # what the critic was before: one shared network on the same joint input for every UAV
    from torchrl.modules import MultiAgentMLP

    shared = MultiAgentMLP(obs_dim + 3, 1, n, centralised=True, share_params=True, depth=1, num_cells=16)
    joint = torch.cat([td["agents", "observation"], td["agents", "action"]], -1)
    out = shared(joint)
    assert torch.allclose(out[:, 0], out[:, 1])  # the same value for every UAV, whatever it is trained on


def test_agent_centric_critic_passes_each_uav_its_own_action_gradient():
    """MADDPG's actor gradient grad_{a^i} Q^i: Q^i reaches UAV i's action only; its value still reads the joint."""
    from tensordict import TensorDict

    from torchrl_ctfde.modules import make_critic

    torch.manual_seed(0)
    critic = make_critic(4, 3, centralised=True, num_cells=[8])
    action = torch.rand(1, 3, 3, requires_grad=True)
    td = TensorDict({("agents", "observation"): torch.randn(1, 3, 4), ("agents", "action"): action}, batch_size=[1])
    q = critic(td)["agents", "state_action_value"][0, :, 0]
    for i in range(3):
        (grad,) = torch.autograd.grad(q[i], action, retain_graph=True)
        assert grad[0, i].abs().sum() > 0
        assert torch.count_nonzero(torch.cat([grad[0, :i], grad[0, i + 1:]])) == 0
    # the value of UAV 0 still depends on the others' actions (centralised)
    other = td.clone()
    other["agents", "action"] = action.detach().clone()
    other["agents", "action"][0, 2] += 1.0
    assert not torch.allclose(critic(other)["agents", "state_action_value"][0, 0], q[0].detach())


def test_td3_option_twin_critics_and_policy_delay():
    """algo.loss=td3: TorchRL's TD3Loss with two critics; the actor moves only every policy_delay updates."""
    from torchrl.objectives import TD3Loss

    from torchrl_ctfde.training.maddpg import gradient_updates as _update

    torch.manual_seed(0)
    cfg = TrainConfig(env=EnvConfig(num_envs=2, max_steps=20), algo=variant_defaults("ctfde"))
    cfg.model.actor_cells = cfg.model.critic_cells = [16]
    cfg.algo.loss, cfg.model.critic_layer_norm = "td3", True
    cfg.optim.batch_size, cfg.optim.updates_per_iteration, cfg.optim.policy_delay = 16, 1, 2
    env = build_env(cfg.env, cfg.algo, seed=0)
    parts = build_components(cfg, env)
    assert isinstance(parts.loss, TD3Loss)
    assert any(isinstance(m, torch.nn.LayerNorm) for m in parts.loss.qvalue_network.modules())
    twins = parts.loss.qvalue_network_params.flatten_keys()
    assert all(v.shape[0] == 2 for v in twins.values())  # two critics, stacked
    with torch.no_grad():
        parts.buffer.extend(env.rollout(10, parts.policy).reshape(-1))

    critic_before = [v.detach().clone() for v in twins.values()]
    cfg.optim.updates_per_iteration, cfg.optim.policy_delay = 5, 2
    logs = _update(cfg, parts)  # the actor steps at updates 0, 2 and 4, the critics at every one
    assert all(torch.isfinite(torch.tensor(v)) for v in logs.values())
    assert any(not torch.equal(a, b.detach()) for a, b in zip(critic_before, twins.values()))

    def optimiser_steps(optim):
        return {int(s["step"]) for s in optim.state.values()}

    assert optimiser_steps(parts.actor_optim) == {3}
    assert optimiser_steps(parts.critic_optim) == {5}
    _update(cfg, parts, train_actor=False)  # the actor delay: critics only
    assert optimiser_steps(parts.actor_optim) == {3}
    assert optimiser_steps(parts.critic_optim) == {10}


def test_td3_with_model_based_targets_is_refused():
    import dataclasses

    with pytest.raises(ValueError, match="algo.loss"):
        dataclasses.replace(variant_defaults("ctfde_mpc"), loss="td3")


def test_a_run_says_it_tunes_its_constant_before_the_grid_search_starts(tmp_path, caplog, monkeypatch):
    from torchrl_ctfde.planners import TunedIFDSPolicy
    from torchrl_ctfde.training import load_train_config, train

    said_before = []
    tune = TunedIFDSPolicy.tune.__func__

    def watched(cls, *args, **kwargs):
        said_before.append("tuning the constant IFDS action: 8 grid points x 2 instances" in caplog.text)
        return tune(cls, *args, **kwargs)

    monkeypatch.setattr(TunedIFDSPolicy, "tune", classmethod(watched))
    cfg = load_train_config(*SMOKE, "logger.progress=true", "logger.plots=false", "collector.total_frames=80")
    with caplog.at_level("INFO", logger="torchrl"):
        train(cfg, tmp_path, seed=0)
    assert said_before == [True]


def test_the_learning_curves_reference_is_the_runs_tuned_constant(tmp_path):
    from torchrl_ctfde.planners import TunedIFDSPolicy
    from torchrl_ctfde.training import build_env, evaluate_policy, load_train_config, train

    cfg = load_train_config(*SMOKE, "logger.plots=false", "collector.total_frames=80")
    train(cfg, tmp_path, seed=0)
    tuned = TunedIFDSPolicy.load(tmp_path / "tuned_ifds.json")
    assert tuned.scores["seeds"] == [50_000, 50_001]  # training-side instances, not the validation ones
    env = build_env(cfg.env, cfg.algo, num_envs=cfg.logger.eval_instances, seed=cfg.logger.eval_seed)
    want = evaluate_policy(env, tuned, cfg.logger.eval_seed)
    for k in ("return", "success", "collisions"):
        rows = [r for r in csv.reader(open(tmp_path / "scalars" / "eval" / f"tuned_ifds_{k}.csv")) if r]
        assert [int(float(rows[0][0]))] == [0] and float(rows[0][1]) == pytest.approx(want[k])
    assert not list((tmp_path / "scalars" / "eval").glob("fixed_ifds_*"))


def test_a_resumed_search_restores_every_generator_and_continues_as_if_uninterrupted(tmp_path):
    from torchrl_ctfde.training import load_train_config, train

    base = ["algo=ifds_residual_search", *SMOKE, "model.actor_cells=[]", "search.population=4", "search.elite=2",
            "search.instances=2", "model.actor_center=[0.825,3.0,3.0]", "logger.plots=false"]
    train(load_train_config(*base, "search.generations=4"), tmp_path / "straight", seed=0)
    train(load_train_config(*base, "search.generations=2"), tmp_path / "resumed", seed=0)
    rng = torch.load(tmp_path / "resumed" / CHECKPOINT, weights_only=False)["rng"]
    assert set(rng) == {"torch", "python", "numpy", "envs"} and len(rng["envs"]) == 1
    train(load_train_config(*base, "search.generations=4"), tmp_path / "resumed", seed=0)
    a, b = (torch.load(tmp_path / d / CHECKPOINT, weights_only=False)["components"] for d in ("straight", "resumed"))
    torch.testing.assert_close(a["mu"], b["mu"])
    torch.testing.assert_close(a["std"], b["std"])


def test_the_hydra_configs_have_one_home_the_top_level_conf():
    from torchrl_ctfde.training import CONF_DIR

    assert CONF_DIR == ROOT / "conf" and (CONF_DIR / "algo" / "ifds_residual_search.yaml").is_file()
    assert not (ROOT / "torchrl_ctfde" / "conf").exists()


def test_a_checkpoint_of_the_older_loop_is_refused_naming_the_fix(tmp_path):
    from torchrl_ctfde.training import load_train_config, train

    torch.save({"rng": {"torch": torch.get_rng_state()}, "components": {}, "iteration": 1, "frames": 80,
                "wall_time": 0.0}, tmp_path / CHECKPOINT)
    with pytest.raises(ValueError, match="older training loop .* start a new run directory"):
        train(load_train_config(*SMOKE, "logger.plots=false"), tmp_path, seed=0)


def test_a_run_stopped_after_its_last_iteration_validates_its_final_actor_on_resume(tmp_path, monkeypatch):
    from torchrl_ctfde import stopping
    from torchrl_ctfde.training import harness, load_train_config, train

    cfg = load_train_config(*SMOKE, "logger.plots=false", "collector.total_frames=320", "logger.eval_every=2")
    real = harness.MADDPGTraining.iteration

    def last_then_stop(self, frames):  # the signal arrives during the run's last iteration
        out = real(self, frames)
        if frames + out[0] >= 320:
            os.kill(os.getpid(), signal.SIGTERM)
        return out

    monkeypatch.setattr(harness.MADDPGTraining, "iteration", last_then_stop)
    with pytest.raises(stopping.TrainingStopped):
        train(cfg, tmp_path, seed=0)
    monkeypatch.undo()
    assert _steps(tmp_path / "scalars" / "eval" / "return.csv") == [160]  # the last iteration was not validated
    train(cfg, tmp_path, seed=0)
    assert _steps(tmp_path / "scalars" / "eval" / "return.csv") == [160, 320]  # validated before saved as complete


def test_a_run_resumed_with_another_validation_set_rescores_its_kept_actor_on_it(tmp_path):
    from torchrl_ctfde.envs.episodes import penalised_return
    from torchrl_ctfde.evaluation import load_actor_checkpoint
    from torchrl_ctfde.training import evaluate_policy, load_train_config, train

    train(load_train_config(*SMOKE, "logger.plots=false", "collector.total_frames=320"), tmp_path, seed=0)
    first = torch.load(tmp_path / CHECKPOINT, weights_only=False)["best"]
    kept = load_actor_checkpoint(tmp_path / "actor.pt").policy
    assert first["validation"] == (40_000, 2)

    cfg = load_train_config(*SMOKE, "logger.plots=false", "collector.total_frames=320", "logger.eval_instances=3")
    train(cfg, tmp_path, seed=0)
    best = torch.load(tmp_path / CHECKPOINT, weights_only=False)["best"]
    assert best["validation"] == (40_000, 3)
    # the last actor was validated again on the three instances: one more row at the same frame count
    assert _steps(tmp_path / "scalars" / "eval" / "return.csv")[-2:] == [320, 320]
    eval_env = build_env(cfg.env, cfg.algo, num_envs=3, seed=cfg.logger.eval_seed)
    rescored = evaluate_policy(eval_env, kept, cfg.logger.eval_seed)
    last = [_values(tmp_path / "scalars" / "eval" / f"{k}.csv")[-1] for k in ("return", "collisions")]
    # the kept score is the better of the kept actor's and the last actor's, both on the new set
    expected = max(float(penalised_return(rescored["return"], rescored["collisions"])),
                   float(penalised_return(last[0], last[1])))
    assert best["score"] == pytest.approx(expected, abs=1e-4)
