"""Tests of torchrl_ctfde.transforms.MeanFieldTransform (eq. equ71).

The class ``TestMeanFieldTransform`` follows TorchRL's transform test contract
(``TransformBase`` in pytorch/rl's ``test/transforms/_transforms_common.py``),
on ``UAVPathfindingEnv``, on
``VmasEnv("navigation")`` and on a small mock env with the UAV key layout.
Numerics are checked against a brute-force double loop in plain Python.
"""

from __future__ import annotations

import functools
import math
import sys

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import (
    Bounded,
    Composite,
    LazyTensorStorage,
    ReplayBuffer,
    TensorDictReplayBuffer,
    Unbounded,
)
from torchrl.envs import (
    CatTensors,
    Compose,
    EnvBase,
    ParallelEnv,
    SerialEnv,
    TransformedEnv,
    check_env_specs,
)

from torchrl_ctfde.policy_spec import MeanFieldSpec
from torchrl_ctfde.transforms import MeanFieldTransform

from torchrl_ctfde.envs import UAVPathfindingEnv

MP_CTX = "fork" if sys.platform.startswith("linux") else "spawn"

DEVICES = [torch.device("cpu")] + (
    [torch.device("cuda:0")] if torch.cuda.is_available() else []
)
MF_KEY = ("agents", "mean_field_observation")
OBS_KEY = ("agents", "observation")
POS_KEY = ("agents", "position")


# --------------------------------------------------------------------- reference
def brute_force(obs, pos, *, weighting="inverse_distance", radius=None, eps=1e-3,
                normalize_count=True, count_feature=True):
    """Eq. equ71 with a double Python loop over agents, in plain Python floats.

    obs: [*B, n, F], pos: [*B, n, D]. Returns a float64 tensor [*B, n, F (+1)].
    """
    batch_shape = obs.shape[:-2]
    n, f = obs.shape[-2:]
    obs_l = obs.detach().cpu().double().reshape(-1, n, f).tolist()
    pos_l = pos.detach().cpu().double().reshape(-1, n, pos.shape[-1]).tolist()
    out = []
    for zb, pb in zip(obs_l, pos_l):
        rows = []
        for i in range(n):
            acc = [0.0] * f
            total = 0.0
            count = 0
            for j in range(n):
                if j == i:
                    continue
                d = math.dist(pb[i], pb[j])
                if radius is not None and not d < radius:
                    continue
                w = 1.0 if weighting == "uniform" else 1.0 / max(d, eps)
                total += w
                count += 1
                for k in range(f):
                    acc[k] += w * zb[j][k]
            row = [a / total for a in acc] if count else [0.0] * f
            if count_feature:
                row.append(count / max(n - 1, 1) if normalize_count else float(count))
            rows.append(row)
        out.append(rows)
    return torch.tensor(out, dtype=torch.float64).reshape(*batch_shape, n, -1)


# ---------------------------------------------------------------------- mock env
class MockUAVEnv(EnvBase):
    """Tiny env with UAVPathfindingEnv's key layout (agents group, 3-D positions)."""

    def __init__(self, num_envs=2, n_uavs=4, obs_dim=7, device="cpu", seed=0):
        super().__init__(device=device, batch_size=[num_envs])
        self.n_uavs = n_uavs
        b, n = num_envs, n_uavs
        agents = dict(
            observation=Unbounded((b, n, obs_dim), device=self.device),
            position=Unbounded((b, n, 3), device=self.device),
            velocity=Unbounded((b, n, 3), device=self.device),
            goal=Unbounded((b, n, 3), device=self.device),
        )
        self.observation_spec = Composite(
            agents=Composite(agents, shape=(b, n)), shape=(b,)
        )
        self.action_spec = Composite(
            agents=Composite(
                action=Bounded(0.1, 3.0, (b, n, 3), device=self.device), shape=(b, n)
            ),
            shape=(b,),
        )
        self.reward_spec = Composite(
            agents=Composite(reward=Unbounded((b, n, 1), device=self.device), shape=(b, n)),
            shape=(b,),
        )
        bool_spec = functools.partial(
            Bounded, 0, 1, dtype=torch.bool, device=self.device
        )
        self.done_spec = Composite(
            agents=Composite(
                done=bool_spec((b, n, 1)), terminated=bool_spec((b, n, 1)), shape=(b, n)
            ),
            done=bool_spec((b, 1)),
            terminated=bool_spec((b, 1)),
            truncated=bool_spec((b, 1)),
            shape=(b,),
        )
        self.obs_dim = obs_dim
        self._seed = seed
        self._gen = torch.Generator().manual_seed(seed)
        self._pos = torch.zeros(b, n, 3)
        self._vel = torch.zeros(b, n, 3)
        self._goal = torch.zeros(b, n, 3)

    def _set_seed(self, seed):
        self._gen = torch.Generator().manual_seed(int(seed or 0))

    def _obs_td(self):
        rel = self._goal - self._pos
        extra = torch.arange(self.obs_dim - 6, dtype=torch.float32).expand(
            *self._pos.shape[:-1], -1
        )
        obs = torch.cat([rel, self._vel, extra * self._pos[..., :1]], -1)
        b, n = self.batch_size[0], self.n_uavs
        return TensorDict(
            {
                "agents": TensorDict(
                    {
                        "observation": obs,
                        "position": self._pos.clone(),
                        "velocity": self._vel.clone(),
                        "goal": self._goal.clone(),
                    },
                    batch_size=(b, n),
                )
            },
            batch_size=(b,),
        ).to(self.device)

    def _reset(self, tensordict=None, **kwargs):
        b, n = self.batch_size[0], self.n_uavs
        # quantised positions: coincident UAVs happen
        self._pos = torch.randint(0, 3, (b, n, 3), generator=self._gen).float()
        self._goal = torch.randint(0, 5, (b, n, 3), generator=self._gen).float()
        self._vel = torch.zeros(b, n, 3)
        td = self._obs_td()
        td.update(self.full_done_spec.zero())
        return td

    def _step(self, tensordict):
        action = tensordict.get(("agents", "action")).cpu()
        direction = self._goal - self._pos
        self._vel = 0.1 * action * direction
        self._pos = self._pos + self._vel
        td = self._obs_td()
        td.set(("agents", "reward"), -direction.norm(dim=-1, keepdim=True).to(self.device))
        td.update(self.full_done_spec.zero())
        return td


# ---------------------------------------------------------------------- factories
ENV_KINDS = ["mock", "uav", "vmas"]
BATCHED_KINDS = ["uav", "vmas"]


def make_base_env(kind, num_envs=2, n_agents=3, seed=0):
    if kind == "mock":
        return MockUAVEnv(num_envs=num_envs, n_uavs=n_agents, seed=seed)
    if kind == "uav":
        return UAVPathfindingEnv(
            num_envs=num_envs, n_uavs=n_agents, n_targets=2, mode="ctfde", seed=seed
        )
    if kind == "vmas":
        from torchrl.envs.libs.vmas import VmasEnv

        env = VmasEnv("navigation", num_envs=num_envs, n_agents=n_agents)
        env.set_seed(seed)
        return env
    raise ValueError(kind)


def make_transform(kind, extended=False, **kwargs):
    """The transform for `kind`; ``extended=True``: composed into the extended observation as the
    library builds it (MeanFieldSpec.transform: MeanFieldTransform + CatTensors)."""
    if kind == "vmas":
        kwargs.setdefault("position_dims", (0, 2))
    else:
        kwargs.setdefault("position_key", POS_KEY)
    if extended:
        return MeanFieldSpec(normalize_count=True).transform(**kwargs)
    return MeanFieldTransform(**kwargs)


def make_transformed_env(kind, num_envs=2, n_agents=3, **kwargs):
    return TransformedEnv(
        make_base_env(kind, num_envs=num_envs, n_agents=n_agents),
        make_transform(kind, **kwargs),
    )


def positions_of(kind, td, obs=None):
    """Positions used by the transform for the data of `kind` (raw observation)."""
    if kind == "vmas":
        return (td.get(OBS_KEY) if obs is None else obs)[..., 0:2]
    return td.get(POS_KEY)


def close_env(env):
    try:
        env.close()
    except RuntimeError:
        pass


def dummy_data(batch=(2,), n=4, f=5, d=3, device="cpu", dtype=torch.float32, seed=0):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(*batch, n, f, generator=g, dtype=dtype)
    pos = torch.randint(0, 3, (*batch, n, d), generator=g).to(dtype)
    td = TensorDict(
        {"agents": TensorDict({"observation": obs, "position": pos}, (*batch, n))},
        batch_size=batch,
    )
    return td.to(device)


# -------------------------------------------------------------- the test battery
class TestMeanFieldTransform:
    """TorchRL transform contract (cf. ``TransformBase`` in pytorch/rl)."""

    @pytest.mark.parametrize("kind", ENV_KINDS)
    @pytest.mark.parametrize("extended", [False, True])
    def test_single_trans_env_check(self, kind, extended):
        env = make_transformed_env(kind, extended=extended, radius=1.5)
        check_env_specs(env)
        assert MF_KEY in env.observation_spec.keys(True, True)

    @pytest.mark.parametrize("kind", ENV_KINDS)
    def test_serial_trans_env_check(self, kind):
        env = SerialEnv(2, functools.partial(make_transformed_env, kind, extended=True))
        try:
            check_env_specs(env)
            assert env.observation_spec[MF_KEY].shape[:3] == (2, 2, 3)
        finally:
            close_env(env)

    @pytest.mark.parametrize("kind", BATCHED_KINDS)
    def test_parallel_trans_env_check(self, kind):
        env = ParallelEnv(
            2,
            functools.partial(make_transformed_env, kind, extended=True),
            mp_start_method=MP_CTX,
        )
        try:
            check_env_specs(env)
        finally:
            close_env(env)

    @pytest.mark.parametrize("kind", ENV_KINDS)
    def test_trans_serial_env_check(self, kind):
        env = TransformedEnv(
            SerialEnv(2, functools.partial(make_base_env, kind)),
            make_transform(kind, extended=True),
        )
        try:
            check_env_specs(env)
            td = env.rollout(2)
            obs = td["next", "agents", "observation"]
            f = env.base_env.observation_spec[OBS_KEY].shape[-1]
            raw = obs[..., :f]
            pos = positions_of(kind, td["next"], raw)
            expected = brute_force(raw, pos)
            torch.testing.assert_close(
                td["next", *MF_KEY].double(), expected, rtol=1e-5, atol=1e-5
            )
        finally:
            close_env(env)

    @pytest.mark.parametrize("kind", BATCHED_KINDS)
    def test_trans_parallel_env_check(self, kind):
        env = TransformedEnv(
            ParallelEnv(2, functools.partial(make_base_env, kind), mp_start_method=MP_CTX),
            make_transform(kind, extended=True),
        )
        try:
            check_env_specs(env)
        finally:
            close_env(env)

    @pytest.mark.parametrize("device", DEVICES)
    @pytest.mark.parametrize("batch", [(), (3,), (2, 3)])
    @pytest.mark.parametrize("weighting", ["inverse_distance", "uniform"])
    def test_transform_no_env(self, device, batch, weighting):
        td = dummy_data(batch=batch, device=device)
        td.set("dont_touch", torch.ones(*batch, 2, device=device))
        t = MeanFieldTransform(position_key=POS_KEY, weighting=weighting, radius=2.5)
        expected = brute_force(td[OBS_KEY], td[POS_KEY], weighting=weighting, radius=2.5)

        out = t(td.clone())
        assert out[MF_KEY].device == device
        assert out[MF_KEY].dtype == torch.float32
        torch.testing.assert_close(out[MF_KEY].cpu().double(), expected, rtol=1e-5, atol=1e-6)
        assert (out["dont_touch"] == 1).all()
        torch.testing.assert_close(out[OBS_KEY], td[OBS_KEY])  # not concatenated

        out = t._call(td.clone())
        torch.testing.assert_close(out[MF_KEY].cpu().double(), expected, rtol=1e-5, atol=1e-6)

        spec = Composite(
            agents=Composite(
                observation=Bounded(-1, 1, (*batch, 4, 5), device=device),
                position=Unbounded((*batch, 4, 3), device=device),
                shape=(*batch, 4),
            ),
            shape=batch,
        )
        spec = t.transform_observation_spec(spec)
        mf_spec = spec[MF_KEY]
        assert isinstance(mf_spec, Unbounded)
        assert mf_spec.shape == (*batch, 4, 6)
        assert mf_spec.dtype == torch.float32 and mf_spec.device == device
        assert mf_spec.is_in(out[MF_KEY])
        assert isinstance(spec[OBS_KEY], Bounded)  # untouched: only the out-key is written

    @pytest.mark.parametrize("device", DEVICES)
    def test_transform_compose(self, device):
        td = dummy_data(batch=(3,), device=device)
        t = MeanFieldSpec(normalize_count=True).transform(position_key=POS_KEY)
        assert isinstance(t, Compose)
        raw = td[OBS_KEY].clone()
        expected = brute_force(raw, td[POS_KEY])
        for out in (t(td.clone()), t._call(td.clone())):
            torch.testing.assert_close(out[MF_KEY].cpu().double(), expected, rtol=1e-5, atol=1e-6)
            torch.testing.assert_close(out[OBS_KEY], torch.cat([raw, out[MF_KEY]], -1))

        spec = Composite(
            agents=Composite(
                observation=Unbounded((3, 4, 5), device=device),
                position=Unbounded((3, 4, 3), device=device),
                shape=(3, 4),
            ),
            shape=(3,),
        )
        spec = t.transform_observation_spec(spec)
        assert spec[MF_KEY].shape == (3, 4, 6)
        assert spec[OBS_KEY].shape == (3, 4, 11)

    @pytest.mark.parametrize("kind", ENV_KINDS)
    @pytest.mark.parametrize("weighting", ["inverse_distance", "uniform"])
    @pytest.mark.parametrize("extended", [False, True])
    def test_transform_env(self, kind, weighting, extended):
        env = make_transformed_env(kind, num_envs=3, n_agents=4, weighting=weighting,
                                   radius=1.0, extended=extended)
        f = env.base_env.observation_spec[OBS_KEY].shape[-1]
        assert env.observation_spec[MF_KEY].shape == (3, 4, f + 1)
        assert env.observation_spec[OBS_KEY].shape == (3, 4, 2 * f + 1 if extended else f)
        assert OBS_KEY in env.base_env.observation_spec.keys(True, True)
        assert MF_KEY not in env.base_env.observation_spec.keys(True, True)

        def check(data):
            obs = data[OBS_KEY]
            raw = obs[..., :f]
            expected = brute_force(raw, positions_of(kind, data, raw), weighting=weighting,
                                   radius=1.0)
            torch.testing.assert_close(data[MF_KEY].double(), expected, rtol=1e-5, atol=1e-5)
            if extended:
                torch.testing.assert_close(obs[..., f:], data[MF_KEY])

        # reset and step are checked independently
        td = env.reset()
        check(td)
        td = env.rand_step(td)
        check(td["next"])
        td = env.rollout(3)
        check(td)
        check(td["next"])
        assert env.observation_spec.is_in(td["next"].select(*env.observation_spec.keys(True, True)))

    @pytest.mark.parametrize("kind", BATCHED_KINDS)
    def test_transform_env_autoreset(self, kind):
        # episodes end inside the rollout: the transform also runs on partial resets
        if kind == "uav":
            base = UAVPathfindingEnv(num_envs=2, n_uavs=3, n_targets=2, mode="ctfde",
                                     seed=0, max_steps=2)
        else:
            from torchrl.envs.libs.vmas import VmasEnv

            base = VmasEnv("navigation", num_envs=2, n_agents=3, max_steps=2)
        env = TransformedEnv(base, make_transform(kind, extended=True, radius=1.0))
        f = base.observation_spec[OBS_KEY].shape[-1]
        td = env.rollout(5, break_when_any_done=False)
        assert td["next", "done"].any()
        for data in (td, td["next"]):
            raw = data[OBS_KEY][..., :f]
            expected = brute_force(raw, positions_of(kind, data, raw), radius=1.0)
            torch.testing.assert_close(data[MF_KEY].double(), expected, rtol=1e-5, atol=1e-5)

    @pytest.mark.parametrize("kind", ["mock", "uav"])
    def test_transform_env_compose(self, kind):
        from torchrl.envs import RewardSum
        env = TransformedEnv(
            make_base_env(kind),
            Compose(
                make_transform(kind, extended=True),
                RewardSum(in_keys=[("agents", "reward")], out_keys=[("agents", "episode_reward")]),
            ),
        )
        check_env_specs(env)
        td = env.rollout(2)
        assert td["next", *MF_KEY].shape[-1] == env.base_env.observation_spec[OBS_KEY].shape[-1] + 1

    def test_transform_model(self):
        td = dummy_data(batch=(6,), n=4, f=5)
        head = TensorDictModule(nn.Linear(11, 2), in_keys=[OBS_KEY], out_keys=[("agents", "out")])
        model = nn.Sequential(make_transform("mock", extended=True), head)
        out = model(td.clone())
        assert out["agents", "out"].shape == (6, 4, 2)
        expected = brute_force(td[OBS_KEY], td[POS_KEY])
        torch.testing.assert_close(out[MF_KEY].double(), expected, rtol=1e-5, atol=1e-6)
        # the model really reads the extended observation
        z_ext = torch.cat([td[OBS_KEY], expected.float()], -1)
        torch.testing.assert_close(out["agents", "out"], head.module(z_ext), rtol=1e-5, atol=1e-5)

    @pytest.mark.parametrize("rbclass", [ReplayBuffer, TensorDictReplayBuffer])
    @pytest.mark.parametrize("nested", [False, True])
    def test_transform_rb(self, rbclass, nested):
        prefix = ("next",) if nested else ()
        t = MeanFieldTransform(
            in_keys=[(*prefix, *OBS_KEY)],
            out_keys=[(*prefix, *MF_KEY)],
            position_key=(*prefix, *POS_KEY),
            radius=2.0,
        )
        rb = rbclass(storage=LazyTensorStorage(20))
        rb.append_transform(t)
        data = dummy_data(batch=(10,), n=5, f=3)
        if nested:
            data = TensorDict({"next": data}, batch_size=[10])
        rb.extend(data)
        # transforms run at sample time: storage holds raw data
        assert (*prefix, *MF_KEY) not in rb._storage[:].keys(True, True)
        sample = rb.sample(7)
        obs = sample[(*prefix, *OBS_KEY)]
        expected = brute_force(obs, sample[(*prefix, *POS_KEY)], radius=2.0)
        torch.testing.assert_close(sample[(*prefix, *MF_KEY)].double(), expected, rtol=1e-5, atol=1e-6)

    def test_transform_inverse(self):
        t = make_transform("mock", extended=True)
        assert not t.in_keys_inv and not t.out_keys_inv
        td = dummy_data(batch=(3,))
        td.set(("agents", "action"), torch.rand(3, 4, 3))
        inv = t.inv(td.clone())
        assert set(inv.keys(True, True)) == set(td.keys(True, True))
        for key in td.keys(True, True):
            assert (inv[key] == td[key]).all()
        # inside an env, the action reaches the base env untouched
        env = TransformedEnv(MockUAVEnv(num_envs=3, n_uavs=4), t)
        assert env.full_action_spec == env.base_env.full_action_spec
        env.reset()
        env.step(td.select(("agents", "action")))
        # replay buffer extend calls inv: stored data unchanged
        rb = TensorDictReplayBuffer(storage=LazyTensorStorage(5))
        rb.append_transform(MeanFieldTransform(position_key=POS_KEY))
        rb.extend(td)
        assert MF_KEY not in rb._storage[:].keys(True, True)


# ---------------------------------------------------------------------- numerics
class TestMeanFieldNumerics:
    @pytest.mark.parametrize("weighting", ["inverse_distance", "uniform"])
    @pytest.mark.parametrize("radius", [None, 1.2])
    @pytest.mark.parametrize("d", [2, 3])
    def test_matches_brute_force(self, weighting, radius, d):
        td = dummy_data(batch=(4,), n=6, f=3, d=d, dtype=torch.float64, seed=d)
        t = MeanFieldTransform(position_key=POS_KEY, weighting=weighting, radius=radius)
        out = t(td)[MF_KEY]
        assert out.dtype == torch.float64
        expected = brute_force(td[OBS_KEY], td[POS_KEY], weighting=weighting, radius=radius)
        torch.testing.assert_close(out, expected, rtol=1e-12, atol=1e-12)

    def test_hand_computed_inverse_distance(self):
        # agent 0 at the origin, agent 1 at distance 1, agent 2 at distance 3
        obs = torch.tensor([[[0.0], [4.0], [8.0]]])
        pos = torch.tensor([[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [3.0, 0.0, 0.0]]])
        t = MeanFieldTransform(position_key=POS_KEY, normalize_count=False)
        td = TensorDict({"agents": {"observation": obs, "position": pos}}, [1])
        out = t(td)[MF_KEY][0]
        # i=0: w01=1, w02=1/3 -> (4 + 8/3) / (4/3) = 5
        # i=1: w10=1, w12=1/2 -> (0 + 8/2) / (3/2) = 8/3
        # i=2: w20=1/3, w21=1/2 -> (0 + 2) / (5/6) = 12/5
        torch.testing.assert_close(out[:, 0], torch.tensor([5.0, 8.0 / 3.0, 12.0 / 5.0]))
        torch.testing.assert_close(out[:, 1], torch.tensor([2.0, 2.0, 2.0]))

    @pytest.mark.parametrize("weighting", ["inverse_distance", "uniform"])
    def test_no_neighbours_gives_zeros(self, weighting):
        obs = torch.randn(2, 3, 4) + 10
        pos = torch.tensor([[0.0, 0.0], [5.0, 0.0], [5.5, 0.0]]).expand(2, 3, 2)
        t = MeanFieldTransform(position_key=POS_KEY, weighting=weighting, radius=1.0)
        td = TensorDict({"agents": {"observation": obs, "position": pos}}, [2])
        out = t(td)[MF_KEY]
        assert (out[:, 0] == 0).all()  # isolated: zeros and a count of 0
        assert (out[:, 1, -1] == 0.5).all() and (out[:, 2, -1] == 0.5).all()
        torch.testing.assert_close(out[:, 1, :-1], obs[:, 2])
        torch.testing.assert_close(out[:, 2, :-1], obs[:, 1])
        # one agent alone: no neighbours at all
        single = TensorDict({"agents": {"observation": obs[:, :1], "position": pos[:, :1]}}, [2])
        assert (t(single)[MF_KEY] == 0).all()

    @pytest.mark.parametrize("eps", [1e-3, 1e-8, 1e-30])
    def test_coincident_agents_are_finite(self, eps):
        obs = torch.tensor([[[1.0], [2.0], [10.0]]])
        pos = torch.tensor([[[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [2.0, 0.0, 0.0]]])
        t = MeanFieldTransform(position_key=POS_KEY, eps=eps)
        td = TensorDict({"agents": {"observation": obs, "position": pos}}, [1])
        out = t(td)[MF_KEY]
        assert torch.isfinite(out).all()
        # documented: coincident agents weight each other 1/eps (floored at sqrt(tiny))
        w = 1.0 / max(eps, math.sqrt(torch.finfo(torch.float32).tiny))
        expected0 = (w * 2.0 + 0.5 * 10.0) / (w + 0.5)
        torch.testing.assert_close(out[0, 0, 0], torch.tensor(expected0), rtol=1e-5, atol=1e-6)
        if eps == 1e-3:
            torch.testing.assert_close(out.double(), brute_force(obs, pos, eps=eps))

    def test_count_feature_options(self):
        td = dummy_data(batch=(2,), n=5, f=3)
        raw = MeanFieldTransform(position_key=POS_KEY, normalize_count=False)(td.clone())[MF_KEY]
        norm = MeanFieldTransform(position_key=POS_KEY)(td.clone())[MF_KEY]
        none = MeanFieldTransform(position_key=POS_KEY, count_feature=False)(td.clone())[MF_KEY]
        assert (raw[..., -1] == 4).all() and (norm[..., -1] == 1).all()
        assert none.shape == (2, 5, 3)
        torch.testing.assert_close(none, norm[..., :-1])
        spec = Composite(
            agents=Composite(
                observation=Unbounded((2, 5, 3)), position=Unbounded((2, 5, 3)), shape=(2, 5)
            ),
            shape=(2,),
        )
        t = make_transform("mock", extended=True, count_feature=False)
        spec = t.transform_observation_spec(spec)
        assert spec[MF_KEY].shape == (2, 5, 3) and spec[OBS_KEY].shape == (2, 5, 6)

    def test_agent_dim(self):
        g = torch.Generator().manual_seed(1)
        obs = torch.randn(2, 4, 3, 5, generator=g)  # [B, n, 3, 5], agent_dim=-3
        pos = torch.randn(2, 4, 3, generator=g)
        td = TensorDict({"agents": {"observation": obs, "position": pos}}, [2])
        out = make_transform("mock", extended=True, agent_dim=-3)(td)
        mf = out[MF_KEY]
        assert mf.shape == (2, 4, 3, 6)
        expected = brute_force(obs.reshape(2, 4, 15), pos, count_feature=False)
        torch.testing.assert_close(mf[..., :5].reshape(2, 4, 15).double(), expected,
                                   rtol=1e-5, atol=1e-6)
        assert (mf[..., 5] == 1).all()
        assert out[OBS_KEY].shape == (2, 4, 3, 11)
        # scalar observation per agent: agent_dim=-1
        scal = TensorDict({"agents": {"observation": obs[..., 0, 0], "position": pos}}, [2])
        mf = MeanFieldTransform(position_key=POS_KEY, agent_dim=-1)(scal)[MF_KEY]
        assert mf.shape == (2, 4, 2)
        torch.testing.assert_close(
            mf.double(), brute_force(obs[..., 0, :1], pos), rtol=1e-5, atol=1e-6
        )

    def test_multiple_in_keys_composed_with_cat_tensors(self):
        td = dummy_data(batch=(2,), n=4, f=3)
        td.set(("agents", "other"), torch.randn(2, 4, 2))
        mf = MeanFieldTransform(in_keys=[OBS_KEY, ("agents", "other")], position_key=POS_KEY)
        assert mf.out_keys == [("agents", "observation_mean_field"), ("agents", "other_mean_field")]
        # the extended observations in new keys, the observations kept
        t = Compose(mf, *(CatTensors([key, out], out_key=("agents", name), sort=False, del_keys=False)
                          for key, out, name in zip(mf.in_keys, mf.out_keys, ("obs_ext", "other_ext"))))
        out = t(td.clone())
        for key in (OBS_KEY, ("agents", "other")):
            expected = brute_force(td[key], td[POS_KEY])
            torch.testing.assert_close(out["agents", f"{key[-1]}_mean_field"].double(), expected,
                                       rtol=1e-5, atol=1e-6)
        assert out["agents", "obs_ext"].shape == (2, 4, 7)
        assert out["agents", "other_ext"].shape == (2, 4, 5)
        torch.testing.assert_close(out[OBS_KEY], td[OBS_KEY])

    def test_applying_twice_is_harmless(self):
        t = MeanFieldTransform(position_key=POS_KEY, radius=2.0)
        td = dummy_data(batch=(3,), n=5, f=4)
        once = t(td.clone())
        twice = t(t(td.clone()))
        assert set(twice.keys(True, True)) == set(once.keys(True, True))
        for key in once.keys(True, True):
            assert (twice[key] == once[key]).all(), key
        # on data that already holds the extended observation (an env rollout, a replay buffer):
        # it averages what it reads and writes only its out-key; the observation stays as it is
        env = TransformedEnv(MockUAVEnv(num_envs=2, n_uavs=4), make_transform("mock", extended=True))
        data = env.rollout(2)["next"]
        again = env.transform[0](data.clone())
        for key in data.keys(True, True):
            if key != MF_KEY:
                assert (again[key] == data[key]).all(), key
        expected = brute_force(data[OBS_KEY], data[POS_KEY])
        torch.testing.assert_close(again[MF_KEY].double(), expected, rtol=1e-5, atol=1e-6)

    def test_gradients(self):
        obs = torch.randn(3, 5, 4, dtype=torch.float64, requires_grad=True)
        pos = torch.randn(3, 5, 3, dtype=torch.float64)
        pos[:, 1] = pos[:, 0]  # coincident agents: floored distance, finite gradient
        pos.requires_grad_(True)
        t = MeanFieldTransform(position_key=POS_KEY, radius=2.0)
        td = TensorDict({"agents": {"observation": obs, "position": pos}}, [3])
        t(td)[MF_KEY].sum().backward()
        assert torch.isfinite(obs.grad).all() and torch.isfinite(pos.grad).all()
        assert obs.grad.abs().sum() > 0
        torch.autograd.gradcheck(
            lambda o, p: t.mean_field(o, p), (obs.detach().requires_grad_(), pos.detach().requires_grad_())
        )

    def test_large_team_is_vectorised(self):
        # 1024 agents would take minutes with a Python loop over pairs
        td = dummy_data(batch=(1,), n=1024, f=8)
        out = MeanFieldTransform(position_key=POS_KEY, radius=1.5)(td)[MF_KEY]
        assert out.shape == (1, 1024, 9) and torch.isfinite(out).all()

    @pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device (GPU check)")
    def test_cpu_and_cuda_agree(self):
        td = dummy_data(batch=(8,), n=16, f=4)
        t = MeanFieldTransform(position_key=POS_KEY, radius=2.0)
        cpu = t(td.clone())[MF_KEY]
        gpu = t(td.to("cuda").clone())[MF_KEY]
        assert gpu.is_cuda
        torch.testing.assert_close(gpu.cpu(), cpu, rtol=1e-5, atol=1e-5)


from hypothesis import assume, given, settings
from hypothesis import strategies as st

@st.composite
def _cases(draw):
    n = draw(st.integers(1, 6))
    d = draw(st.sampled_from([2, 3]))
    f = draw(st.integers(1, 3))
    b = draw(st.integers(1, 3))
    # a coarse grid makes coincident agents and empty neighbourhoods common
    coord = st.one_of(
        st.integers(-2, 2).map(float),
        st.floats(-3.0, 3.0, allow_nan=False, allow_infinity=False, width=64),
    )
    pos = torch.tensor(draw(st.lists(coord, min_size=b * n * d, max_size=b * n * d)),
                       dtype=torch.float64).reshape(b, n, d)
    obs = torch.tensor(
        draw(st.lists(st.floats(-10, 10, allow_nan=False, width=64),
                      min_size=b * n * f, max_size=b * n * f)),
        dtype=torch.float64,
    ).reshape(b, n, f)
    radius = draw(st.one_of(st.none(), st.floats(0.1, 5.0)))
    weighting = draw(st.sampled_from(["inverse_distance", "uniform"]))
    normalize = draw(st.booleans())
    eps = draw(st.sampled_from([1e-3, 1e-1]))
    return obs, pos, radius, weighting, normalize, eps

@settings(max_examples=150, deadline=None)
@given(_cases())
def test_hypothesis_matches_brute_force(case):
    obs, pos, radius, weighting, normalize, eps = case
    if radius is not None:
        dist = torch.cdist(pos, pos, compute_mode="donot_use_mm_for_euclid_dist")
        assume(((dist - radius).abs() > 1e-9).all())  # no ties at the boundary
    t = MeanFieldTransform(position_key=POS_KEY, weighting=weighting, radius=radius,
                           eps=eps, normalize_count=normalize)
    td = TensorDict({"agents": {"observation": obs, "position": pos}}, [obs.shape[0]])
    out = t(td)[MF_KEY]
    expected = brute_force(obs, pos, weighting=weighting, radius=radius, eps=eps,
                           normalize_count=normalize)
    assert torch.isfinite(out).all()
    torch.testing.assert_close(out, expected, rtol=1e-9, atol=1e-9)


# ------------------------------------------------------------------------ errors
class TestMeanFieldErrors:
    def test_missing_observation_key(self):
        td = dummy_data()
        t = MeanFieldTransform(in_keys=[("agents", "nope")], position_key=POS_KEY)
        with pytest.raises(KeyError, match="nope"):
            t(td)

    def test_missing_position_key(self):
        td = dummy_data()
        t = MeanFieldTransform(position_key=("agents", "where"))
        with pytest.raises(KeyError, match="where"):
            t(td)
        spec = Composite(agents=Composite(observation=Unbounded((2, 4, 5)), shape=(2, 4)),
                         shape=(2,))
        with pytest.raises(KeyError, match="where"):
            t.transform_observation_spec(spec)

    @pytest.mark.parametrize("d", [1, 4])
    def test_bad_position_dim(self, d):
        td = dummy_data(d=d)
        t = MeanFieldTransform(position_key=POS_KEY)
        with pytest.raises(ValueError, match="position"):
            t(td)
        spec = Composite(
            agents=Composite(observation=Unbounded((2, 4, 5)), position=Unbounded((2, 4, d)),
                             shape=(2, 4)),
            shape=(2,),
        )
        with pytest.raises(ValueError, match="position"):
            t.transform_observation_spec(spec)

    @pytest.mark.parametrize("radius", [0.0, -1.0])
    def test_bad_radius(self, radius):
        with pytest.raises(ValueError, match="radius"):
            MeanFieldTransform(radius=radius)

    @pytest.mark.parametrize(
        "kwargs, match",
        [
            (dict(weighting="softmax"), "weighting"),
            (dict(eps=0.0), "eps"),
            (dict(eps=float("inf")), "eps"),
            (dict(agent_dim=1), "agent_dim"),
            (dict(position_key=POS_KEY, position_dims=(0, 2)), "position_dims"),
            (dict(position_dims=(0, 4)), "position_dims"),
            (dict(position_dims=(0, 2), agent_dim=-3), "agent_dim"),
            (dict(out_keys=["a", "b"]), "out_keys"),
            (dict(out_keys=[POS_KEY], position_key=POS_KEY), "position"),
            (dict(out_keys=[OBS_KEY]), "in_keys"),
            (dict(out_keys=[MF_KEY, MF_KEY], in_keys=[OBS_KEY, "x"]), "differ"),
        ],
    )
    def test_bad_parameters(self, kwargs, match):
        with pytest.raises(ValueError, match=match):
            MeanFieldTransform(**kwargs)

    def test_observation_without_agent_dim(self):
        t = MeanFieldTransform(in_keys=["observation"], position_key="position")
        td = TensorDict({"observation": torch.randn(5), "position": torch.randn(5, 3)}, [])
        with pytest.raises(ValueError, match="observation"):
            t(td)
        # a flat [B, F] observation: its "agent dim" would be the env batch dim
        spec = Composite(observation=Unbounded((4, 5)), position=Unbounded((4, 5, 3)), shape=(4,))
        with pytest.raises(ValueError, match="agent dimension"):
            t.transform_observation_spec(spec)

    def test_agent_count_mismatch(self):
        td = dummy_data(n=4)
        td.set(("agents", "position"), torch.randn(2, 4, 3))
        td.set("pos_bad", torch.randn(2, 3, 3))
        t = MeanFieldTransform(position_key="pos_bad")
        with pytest.raises(ValueError, match="pos_bad"):
            t(td)

    def test_non_composite_spec(self):
        with pytest.raises(TypeError, match="Composite"):
            MeanFieldTransform().transform_observation_spec(Unbounded((2, 4, 5)))


# ---------------------------------------------------------------------- docs
def test_docstring_examples():
    import doctest

    from torchrl_ctfde.transforms import mean_field

    result = doctest.testmod(mean_field, optionflags=doctest.NORMALIZE_WHITESPACE)
    assert result.attempted > 0 and result.failed == 0


# ----------------------------------------------------------------------- factory
def test_make_uav_env():
    from torchrl_ctfde.envs.make import make_uav_env

    env = make_uav_env(num_envs=2, n_uavs=3, n_targets=2, seed=0, radius=5.0)
    assert isinstance(env, TransformedEnv)
    assert isinstance(env.transform[0], MeanFieldTransform) and isinstance(env.transform[1], CatTensors)
    f = env.base_env.observation_spec[OBS_KEY].shape[-1]
    assert env.observation_spec[OBS_KEY].shape == (2, 3, 2 * f + 1)
    check_env_specs(env)
    plain = make_uav_env(mean_field=False, mode="ctpde", num_envs=2, n_uavs=3, n_targets=2)
    assert isinstance(plain, TransformedEnv) and isinstance(plain.base_env, UAVPathfindingEnv)
    assert MF_KEY not in plain.observation_spec.keys(True, True)
    assert plain.observation_spec[OBS_KEY].shape == (2, 3, f)
    uniform = make_uav_env(num_envs=2, n_uavs=3, n_targets=2, weighting="uniform",
                           mean_field_kwargs=dict(eps=0.01))
    assert uniform.transform[0].weighting == "uniform" and uniform.transform[0].eps == 0.01
    assert uniform.observation_spec[MF_KEY].shape == (2, 3, f + 1)
    local = make_uav_env(num_envs=2, n_uavs=3, n_targets=2, radius="d_nei")
    assert local.transform[0].radius == local.base_env.scenario.d_nei
    # the default is the training's radius (build_env / make_policy_env), not every other UAV
    assert make_uav_env(num_envs=2, n_uavs=3, n_targets=2).transform[0].radius == local.base_env.scenario.d_nei
    with pytest.raises(ValueError, match="radius"):
        make_uav_env(num_envs=2, n_uavs=3, n_targets=2, radius="far")
    with pytest.raises(ValueError, match="mean_field_kwargs"):
        make_uav_env(num_envs=2, n_uavs=3, n_targets=2, mean_field=False,
                     mean_field_kwargs=dict(eps=0.1))
