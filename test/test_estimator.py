"""Loss-contract tests of MultiStepModelValueEstimator, AdaptiveHorizon and MultiStepDDPGLoss."""
from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import ActorCriticWrapper, MultiAgentMLP
from torchrl.objectives import DDPGLoss, SoftUpdate, ValueEstimators

from torchrl_ctfde.modules import ObservationRewardModel
from torchrl_ctfde.objectives import (
    AdaptiveHorizon,
    MultiStepDDPGLoss,
    MultiStepModelValueEstimator,
    per_sample_model_error,
)

N_AGENTS, OBS_DIM, ACT_DIM = 3, 4, 2
GAMMA = 0.9
GROUP = "agents"


class LinearMultiAgentSystem(nn.Module):
    """True dynamics of a coupled linear multi-agent system.

    ``z_i' = z_i A + a_i B + mean_j(z_j) C`` and ``r_i = z_i w + a_i u``.
    """

    def __init__(self, seed: int = 0) -> None:
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.register_buffer("A", 0.4 * torch.randn(OBS_DIM, OBS_DIM, generator=g))
        self.register_buffer("B", 0.4 * torch.randn(ACT_DIM, OBS_DIM, generator=g))
        self.register_buffer("C", 0.2 * torch.randn(OBS_DIM, OBS_DIM, generator=g))
        self.register_buffer("w", torch.randn(OBS_DIM, 1, generator=g))
        self.register_buffer("u", torch.randn(ACT_DIM, 1, generator=g))

    def forward(self, observation, action):
        coupling = observation.mean(-2, keepdim=True) @ self.C
        next_observation = observation @ self.A + action @ self.B + coupling
        reward = observation @ self.w + action @ self.u
        return next_observation, reward


class PerturbedSystem(LinearMultiAgentSystem):
    """The linear system with an observation bias: an imperfect world model."""

    def __init__(self, bias: float, seed: int = 0) -> None:
        super().__init__(seed)
        self.bias = bias

    def forward(self, observation, action):
        next_observation, reward = super().forward(observation, action)
        return next_observation + self.bias * observation.abs(), reward


class DivergedSystem(LinearMultiAgentSystem):
    """A world model that has diverged: every imagined observation and reward is ``blowup``."""

    def __init__(self, blowup: float, seed: int = 0) -> None:
        super().__init__(seed)
        self.blowup = blowup

    def forward(self, observation, action):
        next_observation, reward = super().forward(observation, action)
        return torch.full_like(next_observation, self.blowup), torch.full_like(reward, self.blowup)


def as_world_model(system: nn.Module, group: str = GROUP) -> TensorDictModule:
    return TensorDictModule(
        system,
        in_keys=[(group, "observation"), (group, "action")],
        out_keys=[("next", group, "observation"), ("next", group, "reward")],
    )


class FlatJointCritic(nn.Module):
    """A centralised critic that joins the agents' features with ``reshape(*batch, -1)``.

    As many hand-written critics do, it cannot be called on a batch with an empty dim (the
    ``-1`` of an empty tensor is ambiguous), so it catches a critic call on zero imagined steps.
    """

    def __init__(self) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(N_AGENTS * (OBS_DIM + ACT_DIM), 16), nn.Tanh(), nn.Linear(16, N_AGENTS)
        )

    def forward(self, observation, action):
        batch = observation.shape[:-2]
        joint = torch.cat([observation, action], -1).reshape(*batch, -1)
        return self.net(joint).reshape(*batch, N_AGENTS, 1)


def make_actor_critic(group: str = GROUP, seed: int = 0, critic_net=None):
    """Seeded actor and critic; ``critic_net`` (a callable) builds the critic's network instead of the MLP."""
    torch.manual_seed(seed)
    actor = TensorDictModule(
        nn.Sequential(
            MultiAgentMLP(
                OBS_DIM, ACT_DIM, N_AGENTS, centralized=False, share_params=True,
                depth=1, num_cells=16, activation_class=nn.Tanh,
            ),
            nn.Tanh(),
        ),
        in_keys=[(group, "observation")],
        out_keys=[(group, "action")],
    )
    critic = TensorDictModule(
        MultiAgentMLP(
            OBS_DIM + ACT_DIM, 1, N_AGENTS, centralized=True, share_params=False,
            depth=1, num_cells=16, activation_class=nn.Tanh,
        ) if critic_net is None else critic_net(),
        in_keys=[(group, "observation"), (group, "action")],
        out_keys=[(group, "state_action_value")],
    )
    return actor, critic


def make_loss(cls=DDPGLoss, group: str = GROUP, set_keys: bool = True, critic_net=None, **kwargs):
    actor, critic = make_actor_critic(group, critic_net=critic_net)
    loss = cls(actor, critic, delay_value=True, **kwargs)
    if set_keys:
        loss.set_keys(
            state_action_value=(group, "state_action_value"),
            reward=(group, "reward"),
            done=(group, "done"),
            terminated=(group, "terminated"),
        )
    SoftUpdate(loss, tau=0.01)
    # the target critic must differ from the online one for the tests to see which is used
    with torch.no_grad():
        for p in loss.target_value_network_params.values(True, True):
            p.add_(0.3 * torch.randn_like(p))
    return loss


def make_batch(batch: int = 6, group: str = GROUP, seed: int = 1, system=None, terminal=True):
    g = torch.Generator().manual_seed(seed)
    system = LinearMultiAgentSystem() if system is None else system
    obs = torch.randn(batch, N_AGENTS, OBS_DIM, generator=g)
    action = torch.rand(batch, N_AGENTS, ACT_DIM, generator=g) * 2 - 1
    with torch.no_grad():
        next_obs, reward = system(obs, action)
    if terminal:
        terminated = torch.rand(batch, N_AGENTS, 1, generator=g) < 0.3
        truncated = torch.rand(batch, N_AGENTS, 1, generator=g) < 0.2
    else:
        terminated = torch.zeros(batch, N_AGENTS, 1, dtype=torch.bool)
        truncated = torch.zeros_like(terminated)
    agents = TensorDict({"observation": obs, "action": action}, [batch, N_AGENTS])
    next_agents = TensorDict(
        {
            "observation": next_obs,
            "reward": reward,
            "done": terminated | truncated,
            "terminated": terminated,
        },
        [batch, N_AGENTS],
    )
    root_done = next_agents["done"].all(-2)
    return TensorDict(
        {
            group: agents,
            "next": {group: next_agents, "done": root_done, "terminated": next_agents["terminated"].all(-2)},
        },
        [batch],
    )


def make_estimator(loss, world_model, horizon, gamma=GAMMA):
    return MultiStepModelValueEstimator(
        gamma=gamma, value_network=loss.actor_critic, world_model=world_model, horizon=horizon
    )


def brute_force(loss, model, td, horizons, gamma=GAMMA, group=GROUP):
    """Per-sample Python loops over eq. (20): returns ``[(states, actions, targets)]``."""
    obs_key, act_key, val_key = (group, "observation"), (group, "action"), (group, "state_action_value")

    def actor(z):
        with loss.target_actor_network_params.to_module(loss.actor_network):
            return loss.actor_network(TensorDict({obs_key: z[None]}, [1]))[act_key][0]

    def critic(z, a):
        with loss.target_value_network_params.to_module(loss.value_network):
            return loss.value_network(TensorDict({obs_key: z[None], act_key: a[None]}, [1]))[val_key][0]

    out = []
    with torch.no_grad():
        for b in range(td.shape[0]):
            n_b = int(horizons[b])
            zs = [td[obs_key][b], td["next", group, "observation"][b]]
            acts = [td[act_key][b]]
            rewards = [td["next", group, "reward"][b]]
            for m in range(1, n_b):
                a = actor(zs[m])
                acts.append(a)
                z, r = model(zs[m][None], a[None])
                zs.append(z[0])
                rewards.append(r[0])
            q_last = critic(zs[n_b], actor(zs[n_b]))
            alive = (~td["next", group, "terminated"][b]).float()
            targets = []
            for n in range(n_b):
                tail = sum(gamma ** (m - n) * rewards[m] for m in range(n + 1, n_b))
                tail = tail + gamma ** (n_b - n) * q_last
                if n == 0:
                    tail = tail * alive
                targets.append(rewards[n] + tail)
            out.append((zs[:n_b], acts, targets))
    return out


# --------------------------------------------------------------------------- adaptive horizon


class TestAdaptiveHorizon:
    def test_equ23_hand_picked(self):
        horizon = AdaptiveHorizon(n_base=6, n_max=5, eps1=0.25, eps2=0.66)
        errors = torch.tensor([0.0, 1.4, 1.6, 3.0, 3.1, 6.0, 7.6, 9.0, 100.0])
        # floor(6 - 0.66 F): 6 -> 5 (upper clamp), 5.076, 4.944, 4.02, 3.954, 2.04, 0.984 -> 1,
        # 0.06 -> 1 (lower clamp), -60 -> 1
        expected = torch.tensor([5, 5, 4, 4, 3, 2, 1, 1, 1])
        got = horizon(errors)
        assert got.dtype == torch.long
        torch.testing.assert_close(got, expected)
        for f, n in zip(errors.tolist(), expected.tolist()):
            assert n == min(max(math.floor(6 - 0.66 * f), 1), 5)

    def test_clamps_and_shape(self):
        horizon = AdaptiveHorizon(n_base=3.5, n_max=10, eps1=0.5, eps2=1.0)
        got = horizon(torch.tensor([[0.0, 0.4], [0.6, 50.0]]))
        torch.testing.assert_close(got, torch.tensor([[3, 3], [2, 1]]))
        assert horizon.max_horizon == 3
        non_finite = horizon(torch.tensor([float("nan"), float("inf")]))
        torch.testing.assert_close(non_finite, torch.tensor([1, 1]))

    def test_model_error_equ22(self):
        horizon = AdaptiveHorizon(eps1=0.25)
        torch.testing.assert_close(
            horizon.model_error(torch.tensor([4.0]), torch.tensor([8.0])), torch.tensor([7.0])
        )

    @pytest.mark.parametrize(
        "kwargs,name",
        [
            ({"n_max": 0}, "n_max"),
            ({"n_max": 2.5}, "n_max"),
            ({"n_base": 0.5}, "n_base"),
            ({"n_base": float("nan")}, "n_base"),
            ({"eps1": 1.5}, "eps1"),
            ({"eps1": -0.1}, "eps1"),
            ({"eps2": -1.0}, "eps2"),
        ],
    )
    def test_bad_input(self, kwargs, name):
        with pytest.raises((ValueError, TypeError), match=name):
            AdaptiveHorizon(**kwargs)


# --------------------------------------------------------------------------- targets


class TestTargets:
    @pytest.mark.parametrize("horizon", [1, AdaptiveHorizon(n_base=6, n_max=1)])
    def test_n1_equals_td0(self, horizon):
        loss = make_loss()
        td = make_batch(16)
        loss.make_value_estimator(ValueEstimators.TD0, gamma=GAMMA)
        td0 = loss.value_estimator.value_estimate(td.clone(), target_params=loss._cached_target_params)
        out_td0 = loss(td.clone())

        loss.make_value_estimator(make_estimator(loss, as_world_model(LinearMultiAgentSystem()), horizon))
        ours = loss.value_estimator.value_estimate(td.clone(), target_params=loss._cached_target_params)
        out_ours = loss(td.clone())
        assert ours.shape == td0.shape == (16, N_AGENTS, 1)
        torch.testing.assert_close(ours, td0)
        for key in ("loss_value", "loss_actor", "target_value", "pred_value"):
            torch.testing.assert_close(out_ours[key], out_td0[key])

    def test_n1_ignores_the_model(self):
        loss = make_loss()
        td = make_batch(8)
        perfect = make_estimator(loss, as_world_model(LinearMultiAgentSystem()), 1)
        wrong = make_estimator(loss, as_world_model(PerturbedSystem(bias=3.0)), 1)
        params = loss._cached_target_params
        torch.testing.assert_close(
            perfect.value_estimate(td.clone(), params), wrong.value_estimate(td.clone(), params)
        )

    @pytest.mark.parametrize("k", [2, 3, 5])
    def test_k_step_equals_brute_force(self, k):
        loss = make_loss()
        system = LinearMultiAgentSystem()
        td = make_batch(6, system=system)
        estimator = make_estimator(loss, as_world_model(system), k)
        params = loss._cached_target_params
        target = estimator.value_estimate(td.clone(), target_params=params)
        imagined = estimator.imagine(td.clone(), target_params=params)["imagined"]
        expected = brute_force(loss, system, td, [k] * 6)
        assert imagined.batch_size == (6, k)
        for b, (states, actions, targets) in enumerate(expected):
            torch.testing.assert_close(target[b], targets[0])
            for n in range(k):
                torch.testing.assert_close(imagined[b, n][GROUP, "observation"], states[n])
                torch.testing.assert_close(imagined[b, n][GROUP, "action"], actions[n])
                torch.testing.assert_close(imagined[b, n]["value_target"], targets[n])
        alive = ~td["next", GROUP, "terminated"]
        torch.testing.assert_close(imagined["mask"][:, 0], torch.ones_like(alive))
        torch.testing.assert_close(imagined["mask"][:, 1:], alive.unsqueeze(1).expand(6, k - 1, N_AGENTS, 1))

    def test_multistep_differs_from_td0(self):
        loss = make_loss()
        system = LinearMultiAgentSystem()
        td = make_batch(6, system=system, terminal=False)
        params = loss._cached_target_params
        y1 = make_estimator(loss, as_world_model(system), 1).value_estimate(td.clone(), params)
        y3 = make_estimator(loss, as_world_model(system), 3).value_estimate(td.clone(), params)
        assert not torch.allclose(y1, y3)

    def test_terminated_sample_target_is_reward(self):
        loss = make_loss()
        td = make_batch(6)
        td["next", GROUP, "terminated"][:] = True
        td["next", GROUP, "done"][:] = True
        y = make_estimator(loss, as_world_model(LinearMultiAgentSystem()), 4).value_estimate(
            td.clone(), loss._cached_target_params
        )
        torch.testing.assert_close(y, td["next", GROUP, "reward"])

    def test_adaptive_per_sample_horizon(self):
        loss = make_loss()
        true_system = LinearMultiAgentSystem()
        model = PerturbedSystem(bias=2.0)
        td = make_batch(8, system=true_system)
        # scale the observations so that the model error, hence N, differs across samples
        scale = torch.linspace(0.2, 4.0, 8).view(8, 1, 1)
        td[GROUP, "observation"] = td[GROUP, "observation"] * scale
        with torch.no_grad():
            nxt, rew = true_system(td[GROUP, "observation"], td[GROUP, "action"])
        td["next", GROUP, "observation"] = nxt
        td["next", GROUP, "reward"] = rew
        rule = AdaptiveHorizon(n_base=6, n_max=5, eps1=0.25, eps2=0.66)
        estimator = make_estimator(loss, as_world_model(model), rule)
        data = td.clone()
        target = estimator.value_estimate(data, loss._cached_target_params)

        f, l_obs, l_rew = per_sample_model_error(
            as_world_model(model), td[GROUP, "observation"], td[GROUP, "action"],
            nxt, rew, td.batch_size, eps1=0.25,
        )
        expected_f = 0.25 * ((model(td[GROUP, "observation"], td[GROUP, "action"])[0] - nxt) ** 2).sum((-2, -1))
        torch.testing.assert_close(f, expected_f)
        expected_n = rule(f)
        torch.testing.assert_close(data["horizon"], expected_n)
        torch.testing.assert_close(data["model_error"], f)
        assert len(set(expected_n.tolist())) >= 3, expected_n
        for b, (_, _, targets) in enumerate(brute_force(loss, model, td, expected_n.tolist())):
            torch.testing.assert_close(target[b], targets[0])
        td["next", GROUP, "terminated"][:] = False
        mask = estimator.imagine(td.clone(), loss._cached_target_params)["imagined", "mask"]
        assert mask.shape[:2] == (8, int(expected_n.max()))
        torch.testing.assert_close(mask.sum(1), expected_n.view(8, 1, 1).expand(8, N_AGENTS, 1))

    def test_extra_batch_dims(self):
        loss = make_loss()
        system = LinearMultiAgentSystem()
        td = make_batch(6, system=system)
        estimator = make_estimator(loss, as_world_model(system), 3)
        params = loss._cached_target_params
        flat = estimator.value_estimate(td.clone(), params)
        folded = estimator.value_estimate(td.clone().reshape(2, 3), params)
        torch.testing.assert_close(folded.reshape(flat.shape), flat)

    def test_forward_writes_advantage(self):
        loss = make_loss()
        system = LinearMultiAgentSystem()
        td = make_batch(6, system=system)
        estimator = make_estimator(loss, as_world_model(system), 2)
        td[GROUP, "state_action_value"] = torch.zeros(6, N_AGENTS, 1)
        estimator(td, target_params=loss._cached_target_params)
        torch.testing.assert_close(td["advantage"], td["value_target"])
        assert td["horizon"].eq(2).all()


# --------------------------------------------------------------------------- loss contract


def learned_world_model(group: str = GROUP) -> ObservationRewardModel:
    torch.manual_seed(3)
    return ObservationRewardModel(
        N_AGENTS, OBS_DIM, ACT_DIM, num_cells=(16, 16),
        observation_key=(group, "observation"), action_key=(group, "action"),
        next_observation_key=("next", group, "observation"), reward_key=("next", group, "reward"),
    )


LOSS_CLASSES = [DDPGLoss, MultiStepDDPGLoss]


class TestLossContract:
    @pytest.mark.parametrize("loss_cls", LOSS_CLASSES)
    @pytest.mark.parametrize("horizon", [3, AdaptiveHorizon()])
    def test_no_grad_to_world_model_or_targets(self, loss_cls, horizon):
        loss = make_loss(loss_cls)
        world_model = learned_world_model()
        loss.make_value_estimator(make_estimator(loss, world_model, horizon))
        out = loss(make_batch(8))
        (out["loss_value"] + out["loss_actor"]).backward()
        assert all(p.grad is None for p in world_model.parameters())
        for p in loss.target_value_network_params.values(True, True):
            assert p.grad is None and not p.requires_grad
        assert all(p.grad is not None for p in loss.value_network_params.values(True, True))
        assert all(p.grad is not None for p in loss.actor_network_params.values(True, True))
        # the world model is not part of the loss' parameters (it has its own optimiser)
        wm_ids = {id(p) for p in world_model.parameters()}
        assert not wm_ids & {id(p) for p in loss.parameters()}

    @pytest.mark.parametrize("loss_cls", LOSS_CLASSES)
    def test_inputs_unchanged(self, loss_cls):
        loss = make_loss(loss_cls)
        loss.make_value_estimator(make_estimator(loss, learned_world_model(), AdaptiveHorizon()))
        td = make_batch(8)
        before = td.clone()
        loss(td)
        for key in before.keys(True, True):
            torch.testing.assert_close(td[key], before[key], msg=f"{key} changed")
        new_keys = set(td.keys(True, True)) - set(before.keys(True, True))
        assert new_keys == {"td_error", "horizon", "model_error"}, new_keys

    def test_unknown_keys_raise(self):
        loss = make_loss(MultiStepDDPGLoss)
        estimator = make_estimator(loss, learned_world_model(), 2)
        with pytest.raises(KeyError, match="not_a_key"):
            estimator.set_keys(not_a_key="x")
        with pytest.raises(ValueError, match="not_a_key"):
            loss.set_keys(not_a_key="x")
        # every key of the dataclass can be set, including the inherited ones
        estimator.set_keys(
            advantage="adv", value_target="vt", steps_to_next_obs="s", sample_log_prob="lp",
            horizon="N", model_error="F", mask="m",
        )
        assert estimator.tensor_keys.horizon == "N"
        with pytest.raises(KeyError, match="value network"):
            estimator.set_keys(value=("agents", "nope"))

    @pytest.mark.parametrize("loss_cls", LOSS_CLASSES)
    @pytest.mark.parametrize("order", ["keys_first", "estimator_first"])
    def test_nested_multiagent_keys(self, loss_cls, order):
        group = "uavs"
        loss = make_loss(loss_cls, group=group, set_keys=False)
        world_model = learned_world_model(group)
        estimator = make_estimator(loss, world_model, AdaptiveHorizon())
        estimator.set_keys(observation=(group, "observation"), action=(group, "action"))
        keys = dict(
            state_action_value=(group, "state_action_value"), reward=(group, "reward"),
            done=(group, "done"), terminated=(group, "terminated"),
        )
        if order == "keys_first":
            loss.set_keys(**keys)
            loss.make_value_estimator(estimator)
            if loss_cls is DDPGLoss:
                # the stock loss does not forward keys to an estimator instance
                loss.set_keys(**keys)
        else:
            loss.make_value_estimator(estimator)
            loss.set_keys(**keys)
        assert estimator.tensor_keys.reward == (group, "reward")
        td = make_batch(8, group=group)
        out = loss(td)
        assert out["loss_value"].isfinite() and out["loss_actor"].isfinite()
        assert td["horizon"].shape == (8,)

    @pytest.mark.parametrize("loss_cls", LOSS_CLASSES)
    def test_reduction(self, loss_cls):
        td = make_batch(8)
        outs = {}
        for reduction in ("none", "mean", "sum"):
            loss = make_loss(loss_cls, reduction=reduction)
            loss.make_value_estimator(make_estimator(loss, learned_world_model(), 3))
            outs[reduction] = loss(td.clone())
        none = outs["none"]
        assert none["loss_value"].shape == (8, N_AGENTS)
        assert none["loss_actor"].shape == (8, N_AGENTS)
        for key in ("loss_value", "loss_actor"):
            assert outs["mean"][key].shape == ()
            torch.testing.assert_close(outs["mean"][key], none[key].mean())
            torch.testing.assert_close(outs["sum"][key], none[key].sum())

    @pytest.mark.parametrize("loss_cls", LOSS_CLASSES)
    def test_state_dict_round_trip(self, loss_cls):
        loss = make_loss(loss_cls)
        loss.make_value_estimator(make_estimator(loss, learned_world_model(), AdaptiveHorizon()))
        td = make_batch(8)
        expected = loss(td.clone())
        state = loss.state_dict()
        assert "_value_estimator.gamma" in state
        assert not any("world_model" in key for key in state)

        actor, critic = make_actor_critic(seed=123)
        other = loss_cls(actor, critic, delay_value=True)
        other.set_keys(
            state_action_value=(GROUP, "state_action_value"), reward=(GROUP, "reward"),
            done=(GROUP, "done"), terminated=(GROUP, "terminated"),
        )
        SoftUpdate(other, tau=0.01)
        other.make_value_estimator(
            make_estimator(other, learned_world_model(), AdaptiveHorizon(), gamma=0.5)
        )
        assert not torch.allclose(other(td.clone())["loss_value"], expected["loss_value"])
        other.load_state_dict(state)
        got = other(td.clone())
        for key in ("loss_value", "loss_actor", "target_value"):
            torch.testing.assert_close(got[key], expected[key])

    def test_equ19_sums_the_imagined_steps(self):
        k = 3
        loss = make_loss(MultiStepDDPGLoss, reduction="none")
        system = LinearMultiAgentSystem()
        loss.make_value_estimator(make_estimator(loss, as_world_model(system), k))
        td = make_batch(5, system=system)
        out = loss(td.clone())
        expected = torch.zeros(5, N_AGENTS)
        alive = ~td["next", GROUP, "terminated"].squeeze(-1)
        assert not alive.all() and alive.any()
        with torch.no_grad(), loss.value_network_params.to_module(loss.value_network):
            for b, (states, actions, targets) in enumerate(brute_force(loss, system, td, [k] * 5)):
                for n in range(k):
                    step = TensorDict(
                        {(GROUP, "observation"): states[n][None], (GROUP, "action"): actions[n][None]}, [1]
                    )
                    q = loss.value_network(step)[GROUP, "state_action_value"][0]
                    error = ((q - targets[n]) ** 2).squeeze(-1)
                    # nothing is imagined past a real termination
                    expected[b] += error if n == 0 else error * alive[b]
        torch.testing.assert_close(out["loss_value"], expected)
        torch.testing.assert_close(out["horizon_mean"], torch.tensor(float(k)))
        # the stock loss with the same estimator keeps only the n = 0 term
        stock = make_loss(DDPGLoss, reduction="none")
        stock.make_value_estimator(make_estimator(stock, as_world_model(system), k))
        first = stock(td.clone())["loss_value"]
        assert (first <= expected + 1e-6).all() and not torch.allclose(first, expected)

    @pytest.mark.parametrize("blowup", [math.inf, math.nan])
    def test_diverging_world_model_keeps_targets_and_gradients_finite(self, blowup):
        """A diverged model (inf / NaN predictions): terminated targets are r_c, critic gradients finite."""
        loss = make_loss(MultiStepDDPGLoss)
        loss.make_value_estimator(make_estimator(loss, as_world_model(DivergedSystem(blowup)), 4))
        td = make_batch(6)
        dead = td["next", GROUP, "terminated"].squeeze(-1)
        assert dead.any() and (~dead).any()
        y = loss.value_estimator.value_estimate(td.clone(), loss._cached_target_params)
        assert torch.isfinite(y).all()
        torch.testing.assert_close(y[dead], td["next", GROUP, "reward"][dead])
        out = loss(td.clone())
        (out["loss_value"] + out["loss_actor"]).backward()
        assert torch.isfinite(out["loss_value"])
        grads = [p.grad for p in loss.value_network_params.values(True, True) if p.grad is not None]
        assert grads and all(torch.isfinite(g).all() for g in grads)
        # only the real step is usable: horizon 1 everywhere, the TD(0) target
        torch.testing.assert_close(out["horizon_mean"], torch.tensor(1.0))
        one_step = make_estimator(loss, as_world_model(LinearMultiAgentSystem()), 1)
        torch.testing.assert_close(y, one_step.value_estimate(td.clone(), loss._cached_target_params))

    def test_multistep_loss_with_td0_is_stock(self):
        td = make_batch(8)
        ours, stock = make_loss(MultiStepDDPGLoss), make_loss(DDPGLoss)
        for loss in (ours, stock):
            loss.make_value_estimator(ValueEstimators.TD0, gamma=GAMMA)
        a, b = ours(td.clone()), stock(td.clone())
        for key in stock.out_keys:
            torch.testing.assert_close(a[key], b[key])

    @pytest.mark.parametrize("horizon", [1, AdaptiveHorizon(n_base=6, n_max=1)])
    def test_multistep_loss_at_horizon_one_is_td0(self, horizon):
        """N = 1: no imagined step, so no critic call on an empty step dim; the loss is DDPGLoss + TD(0)."""
        with pytest.raises(RuntimeError):
            FlatJointCritic()(torch.zeros(8, 0, N_AGENTS, OBS_DIM), torch.zeros(8, 0, N_AGENTS, ACT_DIM))
        td = make_batch(8)
        ours = make_loss(MultiStepDDPGLoss, critic_net=FlatJointCritic)
        ours.make_value_estimator(make_estimator(ours, as_world_model(LinearMultiAgentSystem()), horizon))
        stock = make_loss(DDPGLoss, critic_net=FlatJointCritic)
        stock.make_value_estimator(ValueEstimators.TD0, gamma=GAMMA)
        got, expected = ours(td.clone()), stock(td.clone())
        for key in stock.out_keys:
            torch.testing.assert_close(got[key], expected[key])
        torch.testing.assert_close(got["horizon_mean"], torch.tensor(1.0))
        (got["loss_value"] + got["loss_actor"]).backward()
        grads = [p.grad for p in ours.value_network_params.values(True, True)]
        assert all(g is not None and torch.isfinite(g).all() for g in grads)

    def test_make_value_estimator_from_class(self):
        loss = make_loss()
        loss.make_value_estimator(
            MultiStepModelValueEstimator, gamma=GAMMA, value_network=loss.actor_critic,
            world_model=learned_world_model(), horizon=2,
        )
        assert isinstance(loss.value_estimator, MultiStepModelValueEstimator)
        td = make_batch(4)
        loss(td)
        assert td["horizon"].eq(2).all()

    def test_stateful_actor_critic_without_target_params(self):
        actor, critic = make_actor_critic()
        system = LinearMultiAgentSystem()
        estimator = MultiStepModelValueEstimator(
            gamma=GAMMA, value_network=ActorCriticWrapper(actor, critic),
            world_model=as_world_model(system), horizon=2,
        )
        td = make_batch(4, system=system)
        assert estimator.value_estimate(td).shape == (4, N_AGENTS, 1)


class TestBadInput:
    def test_bad_horizon(self):
        loss = make_loss()
        wm = learned_world_model()
        with pytest.raises(ValueError, match="horizon"):
            make_estimator(loss, wm, 0)
        with pytest.raises(TypeError, match="horizon"):
            make_estimator(loss, wm, "5")
        with pytest.raises(ValueError, match="gamma"):
            make_estimator(loss, wm, 2, gamma=1.5)

    def test_bad_value_network(self):
        loss = make_loss()
        actor, critic = make_actor_critic()
        with pytest.raises(TypeError, match="value_network"):
            MultiStepModelValueEstimator(
                gamma=GAMMA, value_network=critic, world_model=learned_world_model(), horizon=2
            )
        wrong_critic = TensorDictModule(
            critic.module, in_keys=critic.in_keys, out_keys=[(GROUP, "q")]
        )
        estimator = MultiStepModelValueEstimator(
            gamma=GAMMA, value_network=ActorCriticWrapper(actor, wrong_critic),
            world_model=learned_world_model(), horizon=2,
        )
        with pytest.raises(KeyError, match="value_network"):
            estimator.value_estimate(make_batch(4))

    def test_bad_world_model(self):
        loss = make_loss()
        not_a_model = TensorDictModule(
            nn.Identity(), in_keys=[(GROUP, "observation")], out_keys=[("next", GROUP, "observation")]
        )
        with pytest.raises(ValueError, match="world_model"):
            make_estimator(loss, not_a_model, 2)
        wrong_obs = ObservationRewardModel(N_AGENTS, OBS_DIM + 1, ACT_DIM, num_cells=(8,))
        estimator = make_estimator(loss, wrong_obs, 2)
        with pytest.raises(ValueError, match="world_model expects observations"):
            estimator.value_estimate(make_batch(4), loss._cached_target_params)

        class WrongShape(nn.Module):
            def forward(self, obs, action):
                return obs[..., :-1], obs[..., :1]

        estimator = make_estimator(loss, as_world_model(WrongShape()), 3)
        with pytest.raises(ValueError, match="world_model"):
            estimator.value_estimate(make_batch(4), loss._cached_target_params)

    def test_next_value_rejected(self):
        loss = make_loss()
        estimator = make_estimator(loss, learned_world_model(), 2)
        with pytest.raises(ValueError, match="next_value"):
            estimator.value_estimate(make_batch(4), next_value=torch.zeros(4, N_AGENTS, 1))
