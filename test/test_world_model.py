"""Tests of the joint ObservationRewardModel and ObservationRewardModelLoss (eqs. equ21, equ22), with training smokes."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import MultiAgentMLP
from torchrl.objectives import SoftUpdate

from torchrl_ctfde.modules import JointMLP, ObservationRewardModel, world_model_keys
from torchrl_ctfde.objectives import (
    AdaptiveHorizon,
    MultiStepDDPGLoss,
    MultiStepModelValueEstimator,
    ObservationRewardModelLoss,
)

N_AGENTS, OBS_DIM, ACT_DIM = 3, 4, 2


def linear_system(seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    a = 0.4 * torch.randn(OBS_DIM, OBS_DIM, generator=g)
    b = 0.4 * torch.randn(ACT_DIM, OBS_DIM, generator=g)
    c = 0.2 * torch.randn(OBS_DIM, OBS_DIM, generator=g)
    w = torch.randn(OBS_DIM, 1, generator=g)

    def step(obs, action):
        nxt = obs @ a + action @ b + obs.mean(-2, keepdim=True) @ c
        return nxt, obs @ w + action.sum(-1, keepdim=True)

    return step


def make_batch(batch: int = 32, seed: int = 1, group: str = "agents"):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(batch, N_AGENTS, OBS_DIM, generator=g)
    action = torch.rand(batch, N_AGENTS, ACT_DIM, generator=g) * 2 - 1
    nxt, reward = linear_system()(obs, action)
    return TensorDict(
        {
            group: TensorDict({"observation": obs, "action": action}, [batch, N_AGENTS]),
            "next": {group: TensorDict({"observation": nxt, "reward": reward}, [batch, N_AGENTS])},
        },
        [batch],
    )


def small_model(**kwargs) -> ObservationRewardModel:
    torch.manual_seed(0)
    return ObservationRewardModel(N_AGENTS, OBS_DIM, ACT_DIM, num_cells=(32, 32), **kwargs)


class TestWorldModel:
    def test_shapes_and_keys(self):
        wm = small_model()
        assert wm.in_keys == [("agents", "observation"), ("agents", "action")]
        assert wm.out_keys == [("next", "agents", "observation"), ("next", "agents", "reward")]
        td = wm(make_batch(5).exclude("next"))
        assert td["next", "agents", "observation"].shape == (5, N_AGENTS, OBS_DIM)
        assert td["next", "agents", "reward"].shape == (5, N_AGENTS, 1)
        assert world_model_keys(wm) == (*wm.in_keys, *wm.out_keys)

    def test_joint_not_per_agent(self):
        # a change in agent 0's observation moves the predictions of the other agents
        wm = small_model()
        td = make_batch(1).exclude("next")
        out0 = wm(td.clone())
        td["agents", "observation"][:, 0] += 1.0
        out1 = wm(td)
        for key in wm.out_keys:
            assert not torch.allclose(out0[key][:, 1:], out1[key][:, 1:])

    def test_residual(self):
        wm = small_model()
        last = wm.transition_network.net[-1]
        nn.init.zeros_(last.weight)
        nn.init.zeros_(last.bias)
        td = wm(make_batch(4).exclude("next"))
        torch.testing.assert_close(td["next", "agents", "observation"], td["agents", "observation"])
        direct = small_model(residual=False)
        nn.init.zeros_(direct.transition_network.net[-1].weight)
        nn.init.zeros_(direct.transition_network.net[-1].bias)
        td = direct(make_batch(4).exclude("next"))
        assert (td["next", "agents", "observation"] == 0).all()

    def test_configurable_keys_and_widths(self):
        wm = ObservationRewardModel(
            N_AGENTS, OBS_DIM, ACT_DIM, num_cells=(8,), reward_num_cells=(4, 4),
            observation_key=("uavs", "obs"), action_key=("uavs", "act"),
            next_observation_key=("uavs", "pred_obs"), reward_key=("uavs", "pred_reward"),
        )
        linears = [m for m in wm.reward_network.modules() if isinstance(m, nn.Linear)]
        assert [m.out_features for m in linears] == [4, 4, N_AGENTS]
        td = TensorDict(
            {"uavs": {"obs": torch.randn(2, N_AGENTS, OBS_DIM), "act": torch.randn(2, N_AGENTS, ACT_DIM)}}, [2]
        )
        wm(td)
        assert td["uavs", "pred_obs"].shape == (2, N_AGENTS, OBS_DIM)

    def test_bad_input(self):
        with pytest.raises(ValueError, match="n_agents"):
            ObservationRewardModel(0, OBS_DIM, ACT_DIM)
        with pytest.raises(TypeError, match="observation_dim"):
            ObservationRewardModel(N_AGENTS, 2.5, ACT_DIM)
        with pytest.raises(ValueError, match="next_observation_key"):
            ObservationRewardModel(N_AGENTS, OBS_DIM, ACT_DIM, next_observation_key=("agents", "observation"))
        with pytest.raises(ValueError, match="reward_key"):
            ObservationRewardModel(N_AGENTS, OBS_DIM, ACT_DIM, reward_key=("next", "agents", "observation"))
        wm = small_model()
        td = TensorDict(
            {"agents": {"observation": torch.randn(2, N_AGENTS, OBS_DIM + 1), "action": torch.randn(2, N_AGENTS, ACT_DIM)}},
            [2],
        )
        with pytest.raises(ValueError, match="observation must have shape"):
            wm(td)
        with pytest.raises(ValueError, match="world_model"):
            world_model_keys(TensorDictModule(nn.Identity(), in_keys=["a"], out_keys=["b"]))

    def test_joint_mlp_example(self):
        net = JointMLP(N_AGENTS, OBS_DIM, ACT_DIM, 1, num_cells=(8,))
        assert net(torch.randn(7, N_AGENTS, OBS_DIM), torch.randn(7, N_AGENTS, ACT_DIM)).shape == (7, N_AGENTS, 1)


class TestWorldModelLoss:
    def test_values_equ21_equ22(self):
        wm = small_model()
        loss = ObservationRewardModelLoss(wm, eps1=0.3)
        td = make_batch(16)
        out = loss(td)
        with torch.no_grad():
            pred = wm(td.exclude("next"))
        l_obs = ((pred["next", "agents", "observation"] - td["next", "agents", "observation"]) ** 2)
        l_rew = ((pred["next", "agents", "reward"] - td["next", "agents", "reward"]) ** 2)
        # eq. (21): squared Euclidean norms of the joint errors (sum over agents and features), batch mean
        torch.testing.assert_close(out["loss_observation"], l_obs.sum((-2, -1)).mean())
        torch.testing.assert_close(out["loss_reward"], l_rew.sum((-2, -1)).mean())
        per_sample = 0.3 * l_obs.sum((-2, -1)) + 0.7 * l_rew.sum((-2, -1))
        torch.testing.assert_close(loss.model_error(td), per_sample)
        torch.testing.assert_close(out["model_error"], per_sample.mean())
        assert not out["model_error"].requires_grad

    def test_gradients_reach_the_right_net(self):
        wm = small_model()
        loss = ObservationRewardModelLoss(wm)
        out = loss(make_batch(8))
        out["loss_observation"].backward(retain_graph=True)
        assert all(p.grad is not None for p in wm.transition_network.parameters())
        assert all(p.grad is None for p in wm.reward_network.parameters())
        out["loss_reward"].backward()
        assert all(p.grad is not None for p in wm.reward_network.parameters())

    def test_inputs_unchanged(self):
        loss = ObservationRewardModelLoss(small_model())
        td = make_batch(8)
        before = td.clone()
        loss(td)
        assert set(td.keys(True, True)) == set(before.keys(True, True))
        assert (td == before).all()

    @pytest.mark.parametrize("reduction", ["none", "mean", "sum"])
    def test_reduction(self, reduction):
        td = make_batch(8)
        none = ObservationRewardModelLoss(small_model(), reduction="none")(td)
        out = ObservationRewardModelLoss(small_model(), reduction=reduction)(td)
        for key in ("loss_observation", "loss_reward", "model_error"):
            assert none[key].shape == (8,)
            expected = {"none": none[key], "mean": none[key].mean(), "sum": none[key].sum()}[reduction]
            torch.testing.assert_close(out[key], expected)

    def test_set_keys_nested(self):
        group = "uavs"
        wm = ObservationRewardModel(
            N_AGENTS, OBS_DIM, ACT_DIM, num_cells=(8,),
            observation_key=(group, "observation"), action_key=(group, "action"),
            next_observation_key=("next", group, "observation"), reward_key=("next", group, "reward"),
        )
        loss = ObservationRewardModelLoss(wm)
        with pytest.raises(ValueError, match="not_a_key"):
            loss.set_keys(not_a_key="x")
        td = make_batch(4, group=group)
        with pytest.raises(KeyError):
            loss(td)
        loss.set_keys(
            observation=(group, "observation"), action=(group, "action"), reward=(group, "reward")
        )
        assert loss(td)["loss_observation"].isfinite()
        assert (group, "observation") in loss.in_keys

    def test_state_dict_round_trip(self):
        td = make_batch(8)
        loss = ObservationRewardModelLoss(small_model())
        expected = loss(td)
        torch.manual_seed(42)
        other = ObservationRewardModelLoss(ObservationRewardModel(N_AGENTS, OBS_DIM, ACT_DIM, num_cells=(32, 32)))
        assert not torch.allclose(other(td)["loss_observation"], expected["loss_observation"])
        other.load_state_dict(loss.state_dict())
        got = other(td)
        for key in expected.keys():
            torch.testing.assert_close(got[key], expected[key])

    def test_bad_input(self):
        with pytest.raises(ValueError, match="eps1"):
            ObservationRewardModelLoss(small_model(), eps1=1.2)
        with pytest.raises(ValueError, match="reduction"):
            ObservationRewardModelLoss(small_model(), reduction="avg")
        with pytest.raises(ValueError, match="loss_function"):
            ObservationRewardModelLoss(small_model(), loss_function="huber")
        wrong = ObservationRewardModel(N_AGENTS, OBS_DIM, ACT_DIM, reward_dim=2, num_cells=(8,))
        with pytest.raises(ValueError, match="world_model"):
            ObservationRewardModelLoss(wrong)(make_batch(4))


def _fit(world_model, data, steps: int, batch: int = 64, lr: float = 3e-3):
    loss = ObservationRewardModelLoss(world_model)
    optim = torch.optim.Adam(loss.parameters(), lr=lr)
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        start = loss(data)
    for _ in range(steps):
        idx = torch.randint(data.shape[0], (batch,), generator=g)
        out = loss(data[idx])
        optim.zero_grad()
        (out["loss_observation"] + out["loss_reward"]).backward()
        optim.step()
    with torch.no_grad():
        end = loss(data)
    return start, end


def test_training_smoke_synthetic():
    torch.manual_seed(0)
    data = make_batch(512)
    start, end = _fit(small_model(), data, steps=150)
    assert end["loss_observation"] < 0.3 * start["loss_observation"]
    assert end["loss_reward"] < 0.3 * start["loss_reward"]
    assert end["model_error"] < start["model_error"]


def test_training_smoke_uav_env():
    from torchrl_ctfde.envs import UAVPathfindingEnv as env_cls
    torch.manual_seed(0)
    env = env_cls(num_envs=16, n_uavs=4, n_targets=2, seed=0)
    data = env.rollout(32, break_when_any_done=False).reshape(-1)  # random actions
    n_agents, obs_dim = data["agents", "observation"].shape[-2:]
    act_dim = data["agents", "action"].shape[-1]
    world_model = ObservationRewardModel(n_agents, obs_dim, act_dim, num_cells=(64, 64))
    start, end = _fit(world_model, data, steps=100, batch=128, lr=2e-3)
    assert end["loss_observation"] < 0.5 * start["loss_observation"]
    assert end["loss_reward"] < 0.5 * start["loss_reward"]


def test_ddpg_smoke_uav_env():
    """A few CTFDE-MPC updates on real env data: world model + MultiStepDDPGLoss (Algorithm alg2)."""
    from torchrl_ctfde.envs import UAVPathfindingEnv as env_cls
    torch.manual_seed(0)
    env = env_cls(num_envs=8, n_uavs=3, n_targets=2, seed=1)
    data = env.rollout(16, break_when_any_done=False).reshape(-1)
    n_agents, obs_dim = data["agents", "observation"].shape[-2:]
    act_dim = data["agents", "action"].shape[-1]
    actor = TensorDictModule(
        MultiAgentMLP(obs_dim, act_dim, n_agents, centralized=False, share_params=True, depth=2, num_cells=32),
        in_keys=[("agents", "observation")], out_keys=[("agents", "action")],
    )
    critic = TensorDictModule(
        MultiAgentMLP(obs_dim + act_dim, 1, n_agents, centralized=True, share_params=True, depth=2, num_cells=32),
        in_keys=[("agents", "observation"), ("agents", "action")],
        out_keys=[("agents", "state_action_value")],
    )
    loss = MultiStepDDPGLoss(actor, critic, delay_value=True)
    loss.set_keys(
        state_action_value=("agents", "state_action_value"), reward=("agents", "reward"),
        done=("agents", "done"), terminated=("agents", "terminated"),
    )
    updater = SoftUpdate(loss, tau=0.01)
    world_model = ObservationRewardModel(n_agents, obs_dim, act_dim, num_cells=(64, 64))
    loss.make_value_estimator(
        MultiStepModelValueEstimator(
            gamma=0.99, value_network=loss.actor_critic, world_model=world_model,
            horizon=AdaptiveHorizon(n_base=6, n_max=5, eps1=0.25, eps2=0.66),
        )
    )
    wm_loss = ObservationRewardModelLoss(world_model)
    optim = torch.optim.Adam(loss.parameters(), lr=1e-3)
    wm_optim = torch.optim.Adam(wm_loss.parameters(), lr=1e-3)
    horizons = []
    for _ in range(5):
        batch = data[torch.randint(data.shape[0], (32,))]
        out = loss(batch)
        optim.zero_grad()
        (out["loss_value"] + out["loss_actor"]).backward()
        optim.step()
        updater.step()
        wm_out = wm_loss(batch)
        wm_optim.zero_grad()
        (wm_out["loss_observation"] + wm_out["loss_reward"]).backward()
        wm_optim.step()
        horizons.append(out["horizon_mean"].item())
        assert out["loss_value"].isfinite() and out["loss_actor"].isfinite()
    assert all(1 <= h <= 5 for h in horizons)
