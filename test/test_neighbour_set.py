"""Tests of the neighbour-set layout: ``NeighbourSetTransform`` and ``NeighbourSetActor``.

The transform is checked against a brute-force reference (a Python loop over agents, plain
floats) on seeded scenes, and against TorchRL's transform contract (``TransformBase`` in
pytorch/rl's ``test/transforms/``) on ``UAVPathfindingEnv``; the actor for its invariances
(neighbour order, absent slots, swarm size) and its box.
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
from torchrl.data import Composite, LazyTensorStorage, ReplayBuffer, TensorDictReplayBuffer, Unbounded
from torchrl.envs import Compose, ParallelEnv, RewardSum, SerialEnv, TransformedEnv, check_env_specs

from torchrl_ctfde.envs.scenario import ScenarioConfig
from torchrl_ctfde.envs.uav_env import ACTION_HIGH, ACTION_LOW, UAVPathfindingEnv
from torchrl_ctfde.modules import NeighbourSetActor, NeighbourSetNet, make_neighbour_set_actor
from torchrl_ctfde.transforms import NeighbourSetTransform

MP_CTX = "fork" if sys.platform.startswith("linux") else "spawn"
OBS_KEY = ("agents", "observation")
POS_KEY = ("agents", "position")
VEL_KEY = ("agents", "velocity")
LEN_KEY = ("agents", "info", "path_length")
SET_KEY = ("agents", "neighbour_set")
SHARE_KEY = ("agents", "path_share")
ACTION_KEY = ("agents", "action")
SCENARIO = ScenarioConfig()


# --------------------------------------------------------------------- reference
def brute_force(pos, vel, *, k, radius, v0=1.0):
    """The neighbour set with a Python loop over agents, in plain floats: ``[*B, n, k, 2 d + 1]`` float64."""
    batch, (n, d) = pos.shape[:-2], pos.shape[-2:]
    pos_l = pos.detach().cpu().double().reshape(-1, n, d).tolist()
    vel_l = vel.detach().cpu().double().reshape(-1, n, d).tolist()
    out = []
    for pb, vb in zip(pos_l, vel_l):
        rows = []
        for i in range(n):
            near = sorted((math.dist(pb[i], pb[j]), j) for j in range(n) if j != i)
            near = [(dist, j) for dist, j in near if dist < radius][:k]
            slots = [
                [(pb[j][c] - pb[i][c]) / radius for c in range(d)] + [(vb[j][c] - vb[i][c]) / v0 for c in range(d)]
                + [1.0]
                for _, j in near
            ]
            slots += [[0.0] * (2 * d + 1)] * (k - len(slots))
            rows.append(slots)
        out.append(rows)
    return torch.tensor(out, dtype=torch.float64).reshape(*batch, n, k, 2 * d + 1)


def scene(batch=(3,), n=6, d=3, *, seed=0, scale=2.0, dtype=torch.float32, grid=False):
    """Seeded positions, velocities and path lengths in the env's key layout (``grid``: coincident agents)."""
    g = torch.Generator().manual_seed(seed)
    if grid:
        pos = torch.randint(0, 3, (*batch, n, d), generator=g).to(dtype) * 0.5
    else:
        pos = (torch.rand(*batch, n, d, generator=g, dtype=torch.float64) * scale).to(dtype)
    vel = torch.randn(*batch, n, d, generator=g, dtype=torch.float64).to(dtype)
    length = (torch.rand(*batch, n, 1, generator=g, dtype=torch.float64) * 40).to(dtype)
    agents = TensorDict({"position": pos, "velocity": vel, "info": {"path_length": length}}, (*batch, n))
    return TensorDict({"agents": agents}, batch_size=batch)


def uav_env(num_envs=4, n_uavs=6, seed=0, **kwargs):
    return UAVPathfindingEnv(num_envs=num_envs, n_uavs=n_uavs, n_targets=min(4, n_uavs), mode="ctfde", seed=seed,
                             **kwargs)


def transformed(num_envs=4, n_uavs=6, seed=0, env_kwargs=None, **kwargs):
    base = uav_env(num_envs, n_uavs, seed, **(env_kwargs or {}))
    return TransformedEnv(base, NeighbourSetTransform(scenario=base.scenario, **kwargs))


def check_data(data, k, radius=SCENARIO.d_nei, v0=SCENARIO.v0, le_total=SCENARIO.le_total, atol=1e-6):
    expected = brute_force(data[POS_KEY], data[VEL_KEY], k=k, radius=radius, v0=v0)
    torch.testing.assert_close(data[SET_KEY].double(), expected, rtol=1e-5, atol=atol)
    torch.testing.assert_close(data[SHARE_KEY], data[LEN_KEY] / le_total)


def close_env(env):
    try:
        env.close()
    except RuntimeError:
        pass


# ---------------------------------------------------------------------- numerics
class TestNeighbourSetNumerics:
    @pytest.mark.parametrize("n", [1, 2, 5, 9])
    @pytest.mark.parametrize("k", [1, 3, 8])
    @pytest.mark.parametrize("d", [2, 3])
    def test_matches_brute_force(self, n, k, d):
        td = scene(batch=(4,), n=n, d=d, seed=10 * n + k + d, scale=2.5, dtype=torch.float64)
        t = NeighbourSetTransform(k=k, radius=1.3, v0=0.5, max_path_length=30.0)
        out = t(td.clone())
        assert out[SET_KEY].shape == (4, n, k, 2 * d + 1) and out[SET_KEY].dtype == torch.float64
        expected = brute_force(td[POS_KEY], td[VEL_KEY], k=k, radius=1.3, v0=0.5)
        torch.testing.assert_close(out[SET_KEY], expected, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(out[SHARE_KEY], td[LEN_KEY] / 30.0)
        # the scene is rich enough to exercise the radius cut and the k cap
        present = out[SET_KEY][..., -1]
        if n == 9 and k == 3:
            assert (present.sum(-1) == k).any() and (present.sum(-1) < k).any()

    def test_hand_computed(self):
        # UAV 0 at the origin; 3 at 0.5, 1 at 1.0, 2 at 1.5 along x, 4 at 2.5 (outside the radius 2)
        x = torch.tensor([0.0, 1.0, 1.5, 0.5, 2.5])
        pos = torch.stack([x, torch.zeros(5), torch.ones(5)], -1).unsqueeze(0)
        vel = torch.zeros(1, 5, 3)
        vel[0, 3, 1] = 2.0
        td = TensorDict({"agents": {"position": pos, "velocity": vel,
                                    "info": {"path_length": torch.full((1, 5, 1), 6.0)}}}, [1])
        out = NeighbourSetTransform(k=3, radius=2.0, v0=4.0, max_path_length=30.0)(td)
        s = out[SET_KEY][0, 0]
        torch.testing.assert_close(s[:, 0], torch.tensor([0.25, 0.5, 0.75]))  # nearest first: 3, 1, 2
        torch.testing.assert_close(s[0, 3:6], torch.tensor([0.0, 0.5, 0.0]))  # (v_3 - v_0) / v0
        assert (s[:, -1] == 1).all()
        # UAV 4 (2.5): only UAV 2 (1.0 away) and UAV 1 (1.5 away) are within 2; its third slot is empty
        s4 = out[SET_KEY][0, 4]
        torch.testing.assert_close(s4[:, 0], torch.tensor([-0.5, -0.75, 0.0]))
        torch.testing.assert_close(s4[:, -1], torch.tensor([1.0, 1.0, 0.0]))
        assert (s4[2] == 0).all()
        torch.testing.assert_close(out[SHARE_KEY], torch.full((1, 5, 1), 0.2))

    def test_self_excluded_and_radius_strict(self):
        pos = torch.tensor([[[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [0.0, 1.999, 0.0]]])
        td = TensorDict({"agents": {"position": pos, "velocity": torch.zeros(1, 3, 3),
                                    "info": {"path_length": torch.zeros(1, 3, 1)}}}, [1])
        out = NeighbourSetTransform(k=3, radius=2.0)(td)[SET_KEY][0]
        # at exactly the radius a UAV is not a neighbour; no UAV is its own neighbour
        assert out[0, :, -1].tolist() == [1.0, 0.0, 0.0]
        torch.testing.assert_close(out[0, 0, :3], torch.tensor([0.0, 0.9995, 0.0]))
        assert out[1, :, -1].tolist() == [0.0, 0.0, 0.0]

    def test_coincident_uavs(self):
        # UAVs 0, 1, 2 at one point, 3 nearby: the coincident ones are neighbours at distance 0,
        # ordered by index, with finite zero relative positions
        pos = torch.tensor([[[1.0, 1.0, 1.0]] * 3 + [[1.5, 1.0, 1.0]]])
        vel = torch.arange(12.0).reshape(1, 4, 3)
        td = TensorDict({"agents": {"position": pos, "velocity": vel,
                                    "info": {"path_length": torch.zeros(1, 4, 1)}}}, [1])
        out = NeighbourSetTransform(k=3, radius=2.0)(td)[SET_KEY]
        assert torch.isfinite(out).all()
        torch.testing.assert_close(out.double(), brute_force(pos, vel, k=3, radius=2.0))
        torch.testing.assert_close(out[0, 0, :2, :3], torch.zeros(2, 3))
        torch.testing.assert_close(out[0, 0, :2, 3:6], torch.stack([vel[0, 1] - vel[0, 0], vel[0, 2] - vel[0, 0]]))
        torch.testing.assert_close(out[0, 0, 2, :3], torch.tensor([0.25, 0.0, 0.0]))
        # all UAVs at one point
        same = scene(batch=(2,), n=5, seed=3)
        same.set(POS_KEY, torch.zeros(2, 5, 3))
        out = NeighbourSetTransform(k=6, radius=1.0)(same)[SET_KEY]
        assert torch.isfinite(out).all()
        assert out[..., -1].sum(-1).eq(4).all()  # four others, two empty slots

    @pytest.mark.parametrize("n", [1, 2, 3])
    def test_fewer_uavs_than_slots(self, n):
        td = scene(batch=(2,), n=n, seed=n, scale=0.5)
        out = NeighbourSetTransform(k=4, radius=2.0)(td)
        s = out[SET_KEY]
        assert s.shape == (2, n, 4, 7) and torch.isfinite(s).all()
        assert (s[..., -1].sum(-1) == n - 1).all()  # every other UAV, the rest padding
        assert (s[..., n - 1:, :] == 0).all()
        torch.testing.assert_close(s.double(), brute_force(td[POS_KEY], td[VEL_KEY], k=4, radius=2.0))

    def test_coincident_grid_scenes(self):
        # quantised positions: many coincident UAVs and exact distance ties (lower index first)
        for seed in range(5):
            td = scene(batch=(4,), n=7, seed=seed, grid=True)
            out = NeighbourSetTransform(k=5, radius=1.2)(td)[SET_KEY]
            assert torch.isfinite(out).all()
            torch.testing.assert_close(out.double(), brute_force(td[POS_KEY], td[VEL_KEY], k=5, radius=1.2))

    def test_nan_position_is_nobodys_neighbour(self):
        td = scene(batch=(1,), n=4, seed=1, scale=0.5)
        pos = td[POS_KEY].clone()
        pos[0, 2] = float("nan")
        td.set(POS_KEY, pos)
        out = NeighbourSetTransform(k=3, radius=2.0)(td)[SET_KEY]
        assert torch.isfinite(out).all()
        assert (out[0, 2] == 0).all()
        assert (out[0, [0, 1, 3], :, -1].sum(-1) == 2).all()

    def test_gradients(self):
        td = scene(batch=(2,), n=5, seed=4, scale=1.0, dtype=torch.float64)
        pos = td[POS_KEY].clone()
        pos[:, 1] = pos[:, 0]  # coincident UAVs
        pos.requires_grad_(True)
        vel = td[VEL_KEY].clone().requires_grad_(True)
        t = NeighbourSetTransform(k=3, radius=2.0)
        t.neighbour_set(pos, vel).sum().backward()
        assert torch.isfinite(pos.grad).all() and torch.isfinite(vel.grad).all()
        # away from ties and from the radius the set is smooth in the positions and velocities
        distinct = td[POS_KEY].clone().requires_grad_(True)
        torch.autograd.gradcheck(lambda p, v: t.neighbour_set(p, v), (distinct, vel.detach().requires_grad_()))

    def test_large_team_is_vectorised(self):
        td = scene(batch=(1,), n=512, seed=0, scale=10.0)
        out = NeighbourSetTransform(k=8, radius=2.0)(td)[SET_KEY]
        assert out.shape == (1, 512, 8, 7) and torch.isfinite(out).all()
        # nearest first everywhere: the distances of the present slots do not decrease
        dist = (out[..., :3] * 2.0).norm(dim=-1)
        present = out[..., -1] > 0
        assert ((dist[..., 1:] >= dist[..., :-1] - 1e-6) | ~present[..., 1:]).all()

    def test_defaults_from_scenario(self):
        t = NeighbourSetTransform()
        assert (t.k, t.radius, t.v0, t.max_path_length) == (4, SCENARIO.d_nei, SCENARIO.v0, SCENARIO.le_total)
        custom = ScenarioConfig(d_nei=3.0, v0=2.0, le_total=20.0)
        t = NeighbourSetTransform(scenario=custom, radius=2.5)
        assert (t.radius, t.v0, t.max_path_length) == (2.5, 2.0, 20.0)
        assert t.in_keys == [POS_KEY, VEL_KEY, LEN_KEY] and t.out_keys == [SET_KEY, SHARE_KEY]


# -------------------------------------------------------------- the test battery
class TestNeighbourSetTransform:
    """TorchRL transform contract (cf. ``TransformBase`` in pytorch/rl)."""

    @pytest.mark.parametrize("concat", [False, True])
    def test_single_trans_env_check(self, concat):
        env = transformed(num_envs=4, n_uavs=6, k=4, concat=concat)
        check_env_specs(env)
        spec = env.observation_spec
        assert spec[SET_KEY].shape == (4, 6, 4, 7) and spec[SHARE_KEY].shape == (4, 6, 1)
        d = env.base_env.observation_dim
        assert spec[OBS_KEY].shape == (4, 6, d + 4 * 7 + 1 if concat else d)
        assert SET_KEY not in env.base_env.observation_spec.keys(True, True)

    @pytest.mark.parametrize("concat", [False, True])
    def test_transform_env(self, concat):
        env = transformed(num_envs=3, n_uavs=6, k=3, concat=concat)
        d = env.base_env.observation_dim

        def check(data):
            check_data(data, k=3)
            if concat:
                obs = data[OBS_KEY]
                torch.testing.assert_close(obs[..., d:d + 21], data[SET_KEY].flatten(-2))
                torch.testing.assert_close(obs[..., -1:], data[SHARE_KEY])

        # reset and step are checked independently
        td = env.reset()
        assert SET_KEY in td.keys(True, True) and SHARE_KEY in td.keys(True, True)
        check(td)
        assert (td[SHARE_KEY] == 0).all()
        td = env.rand_step(td)
        assert SET_KEY in td["next"].keys(True, True)
        check(td["next"])
        assert env.observation_spec.is_in(td["next"].select(*env.observation_spec.keys(True, True)))
        td = env.rollout(5)
        check(td)
        check(td["next"])
        assert (td["next", *SHARE_KEY] > 0).any()  # the path grows
        assert td["next", *SET_KEY][..., -1].sum() > 0  # neighbours at the start band

    def test_transform_env_autoreset(self):
        env = transformed(num_envs=2, n_uavs=3, k=2, env_kwargs=dict(max_steps=2))
        td = env.rollout(5, break_when_any_done=False)
        assert td["next", "done"].any()
        check_data(td, k=2)
        check_data(td["next"], k=2)

    def test_transform_env_compose(self):
        base = uav_env(num_envs=2, n_uavs=4)
        env = TransformedEnv(base, Compose(
            NeighbourSetTransform(k=2, scenario=base.scenario, concat=True),
            RewardSum(in_keys=[("agents", "reward")], out_keys=[("agents", "episode_reward")]),
        ))
        check_env_specs(env)
        check_data(env.rollout(2)["next"], k=2)

    def test_serial_trans_env_check(self):
        env = SerialEnv(2, functools.partial(transformed, num_envs=2, n_uavs=4, k=2))
        try:
            check_env_specs(env)
            assert env.observation_spec[SET_KEY].shape == (2, 2, 4, 2, 7)
        finally:
            close_env(env)

    def test_trans_serial_env_check(self):
        env = TransformedEnv(SerialEnv(2, functools.partial(uav_env, num_envs=2, n_uavs=4)),
                             NeighbourSetTransform(k=2, concat=True))
        try:
            check_env_specs(env)
            check_data(env.rollout(2)["next"], k=2)
        finally:
            close_env(env)

    def test_parallel_trans_env_check(self):
        env = ParallelEnv(2, functools.partial(transformed, num_envs=2, n_uavs=4, k=2), mp_start_method=MP_CTX)
        try:
            check_env_specs(env)
        finally:
            close_env(env)

    @pytest.mark.parametrize("batch", [(), (3,), (2, 3)])
    def test_transform_no_env(self, batch):
        td = scene(batch=batch, n=5, seed=7)
        td.set("dont_touch", torch.ones(*batch, 2))
        t = NeighbourSetTransform(k=3, radius=1.5, v0=2.0, max_path_length=25.0)
        expected = brute_force(td[POS_KEY], td[VEL_KEY], k=3, radius=1.5, v0=2.0)
        for out in (t(td.clone()), t._call(td.clone())):
            torch.testing.assert_close(out[SET_KEY].double(), expected, rtol=1e-5, atol=1e-6)
            torch.testing.assert_close(out[SHARE_KEY], td[LEN_KEY] / 25.0)
            assert (out["dont_touch"] == 1).all()
            for key in td.keys(True, True):
                assert (out[key] == td[key]).all(), key  # only the out-keys are written
        spec = Composite(
            agents=Composite(
                position=Unbounded((*batch, 5, 3)),
                velocity=Unbounded((*batch, 5, 3)),
                info=Composite(path_length=Unbounded((*batch, 5, 1)), shape=(*batch, 5)),
                shape=(*batch, 5),
            ),
            shape=batch,
        )
        spec = t.transform_observation_spec(spec)
        assert spec[SET_KEY].shape == (*batch, 5, 3, 7) and spec[SHARE_KEY].shape == (*batch, 5, 1)
        assert spec[SET_KEY].dtype == torch.float32
        out = t(td.clone())
        assert spec[SET_KEY].is_in(out[SET_KEY]) and spec[SHARE_KEY].is_in(out[SHARE_KEY])

    def test_transform_no_env_concat(self):
        td = scene(batch=(4,), n=5, seed=8)
        td.set(OBS_KEY, torch.randn(4, 5, 10))
        t = NeighbourSetTransform(k=2, radius=1.5, concat=True)
        out = t(td.clone())
        torch.testing.assert_close(out[OBS_KEY], torch.cat([td[OBS_KEY], out[SET_KEY].flatten(-2), out[SHARE_KEY]],
                                                           -1))
        spec = Composite(agents=Composite(
            observation=Unbounded((4, 5, 10)), position=Unbounded((4, 5, 3)), velocity=Unbounded((4, 5, 3)),
            info=Composite(path_length=Unbounded((4, 5, 1)), shape=(4, 5)), shape=(4, 5)), shape=(4,))
        assert t.transform_observation_spec(spec)[OBS_KEY].shape == (4, 5, 10 + 2 * 7 + 1)

    def test_transform_model(self):
        td = scene(batch=(6,), n=4, seed=9)
        td.set(OBS_KEY, torch.randn(6, 4, 5))
        t = NeighbourSetTransform(k=2, radius=1.5, concat=True)
        head = TensorDictModule(nn.Linear(5 + 2 * 7 + 1, 2), in_keys=[OBS_KEY], out_keys=[("agents", "out")])
        out = nn.Sequential(t, head)(td.clone())
        assert out["agents", "out"].shape == (6, 4, 2)
        expected = brute_force(td[POS_KEY], td[VEL_KEY], k=2, radius=1.5)
        torch.testing.assert_close(out[SET_KEY].double(), expected, rtol=1e-5, atol=1e-6)

    @pytest.mark.parametrize("rbclass", [ReplayBuffer, TensorDictReplayBuffer])
    @pytest.mark.parametrize("nested", [False, True])
    def test_transform_rb(self, rbclass, nested):
        prefix = ("next",) if nested else ()
        t = NeighbourSetTransform(
            in_keys=[(*prefix, *POS_KEY), (*prefix, *VEL_KEY), (*prefix, *LEN_KEY)],
            out_keys=[(*prefix, *SET_KEY), (*prefix, *SHARE_KEY)],
            k=3, radius=1.5,
        )
        rb = rbclass(storage=LazyTensorStorage(20))
        rb.append_transform(t)
        data = scene(batch=(10,), n=5, seed=11)
        if nested:
            data = TensorDict({"next": data}, batch_size=[10])
        rb.extend(data)
        assert (*prefix, *SET_KEY) not in rb._storage[:].keys(True, True)  # transformed at sample time
        sample = rb.sample(7)
        expected = brute_force(sample[(*prefix, *POS_KEY)], sample[(*prefix, *VEL_KEY)], k=3, radius=1.5)
        torch.testing.assert_close(sample[(*prefix, *SET_KEY)].double(), expected, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(sample[(*prefix, *SHARE_KEY)], sample[(*prefix, *LEN_KEY)] / SCENARIO.le_total)

    def test_transform_inverse(self):
        t = NeighbourSetTransform(k=2)
        assert not t.in_keys_inv and not t.out_keys_inv
        td = scene(batch=(3,), n=4)
        td.set(ACTION_KEY, torch.rand(3, 4, 3))
        inv = t.inv(td.clone())
        assert set(inv.keys(True, True)) == set(td.keys(True, True))
        env = transformed(num_envs=2, n_uavs=4, k=2)
        assert env.full_action_spec == env.base_env.full_action_spec

    def test_applying_twice_is_harmless(self):
        t = NeighbourSetTransform(k=3, radius=1.5)
        td = scene(batch=(3,), n=5, seed=12)
        once, twice = t(td.clone()), t(t(td.clone()))
        for key in once.keys(True, True):
            assert (twice[key] == once[key]).all(), key


# ------------------------------------------------------------------------ errors
class TestNeighbourSetErrors:
    @pytest.mark.parametrize("k", [0, -1])
    def test_bad_k(self, k):
        with pytest.raises(ValueError, match=r"NeighbourSetTransform: k must be an integer >= 1"):
            NeighbourSetTransform(k=k)

    def test_non_integer_k(self):
        with pytest.raises(TypeError, match="k must be an integer"):
            NeighbourSetTransform(k=2.5)

    def test_k_checked_before_anything_else(self):
        with pytest.raises(ValueError, match="k must"):
            NeighbourSetTransform(k=0, radius=-1.0, in_keys=["only_one"])

    @pytest.mark.parametrize("name", ["radius", "v0", "max_path_length"])
    @pytest.mark.parametrize("value", [0.0, -1.0, float("inf"), float("nan")])
    def test_bad_scales(self, name, value):
        with pytest.raises(ValueError, match=f"NeighbourSetTransform: {name} must be a positive finite number"):
            NeighbourSetTransform(**{name: value})

    @pytest.mark.parametrize(
        "kwargs, match",
        [
            (dict(in_keys=[POS_KEY, VEL_KEY]), "in_keys"),
            (dict(in_keys=POS_KEY), "in_keys"),
            (dict(out_keys=[SET_KEY]), "out_keys"),
            (dict(out_keys=[SET_KEY, SET_KEY]), "differ"),
            (dict(out_keys=[POS_KEY, SHARE_KEY]), "differ"),
            (dict(out_keys=[OBS_KEY, SHARE_KEY]), "observation key"),
        ],
    )
    def test_bad_keys(self, kwargs, match):
        with pytest.raises(ValueError, match=match):
            NeighbourSetTransform(**kwargs)

    def test_bad_scenario(self):
        with pytest.raises(TypeError, match="ScenarioConfig"):
            NeighbourSetTransform(scenario={"d_nei": 2.0})

    def test_env_scenario_mismatch(self):
        base = uav_env(num_envs=2, n_uavs=4, scenario=ScenarioConfig(d_nei=3.0))
        with pytest.raises(ValueError, match="radius.*scenario=env.scenario"):
            TransformedEnv(base, NeighbourSetTransform(k=2)).observation_spec
        # the env's scenario, or explicit values, are accepted
        TransformedEnv(base, NeighbourSetTransform(k=2, scenario=base.scenario)).observation_spec
        TransformedEnv(base, NeighbourSetTransform(k=2, radius=2.0)).observation_spec

    def test_missing_keys(self):
        td = scene()
        del td["agents", "velocity"]
        with pytest.raises(KeyError, match="velocity"):
            NeighbourSetTransform()(td)
        with pytest.raises(KeyError, match="observation"):
            NeighbourSetTransform(concat=True)(scene())
        spec = Composite(agents=Composite(position=Unbounded((2, 4, 3)), shape=(2, 4)), shape=(2,))
        with pytest.raises(KeyError, match="velocity"):
            NeighbourSetTransform().transform_observation_spec(spec)

    @pytest.mark.parametrize("d", [1, 4])
    def test_bad_position_dim(self, d):
        with pytest.raises(ValueError, match="2-D or 3-D positions"):
            NeighbourSetTransform()(scene(d=d))

    def test_shape_mismatch(self):
        td = scene(n=4)
        td.set("vel", torch.zeros(3, 5, 3))
        with pytest.raises(ValueError, match="vel"):
            NeighbourSetTransform(in_keys=[POS_KEY, "vel", LEN_KEY])(td)
        td.set("len", torch.zeros(3, 4, 2))
        with pytest.raises(ValueError, match="len"):
            NeighbourSetTransform(in_keys=[POS_KEY, VEL_KEY, "len"])(td)
        td.set("flat_obs", torch.zeros(3, 20))
        with pytest.raises(ValueError, match="concat=True needs an observation 'flat_obs'"):
            NeighbourSetTransform(concat=True, observation_key="flat_obs")(td)

    def test_non_composite_spec(self):
        with pytest.raises(TypeError, match="Composite"):
            NeighbourSetTransform().transform_observation_spec(Unbounded((2, 4, 3)))


# ------------------------------------------------------------------------- actor
def set_inputs(batch=(4,), n=6, k=5, obs_dim=12, seed=0, dtype=torch.float32):
    """Seeded actor inputs with a random number of present slots, scattered among the slots."""
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(*batch, n, obs_dim, generator=g, dtype=dtype)
    feats = torch.randn(*batch, n, k, 6, generator=g, dtype=dtype)
    present = torch.rand(*batch, n, k, 1, generator=g) < 0.6
    present[..., 0, :, :] = False  # UAV 0 has an empty set in every batch entry
    neighbours = torch.cat([feats, torch.ones(*batch, n, k, 1, dtype=dtype)], -1) * present
    share = torch.rand(*batch, n, 1, generator=g, dtype=dtype)
    return obs, neighbours, share


def as_td(obs, neighbours, share):
    batch = obs.shape[:-2]
    agents = TensorDict({"observation": obs, "neighbour_set": neighbours, "path_share": share}, obs.shape[:-1])
    return TensorDict({"agents": agents}, batch_size=batch)


def small_actor(obs_dim=12, k=5, seed=0, **kwargs):
    torch.manual_seed(seed)
    actor = make_neighbour_set_actor(obs_dim, k, num_cells=(32, 32), set_cells=(16, 16), **kwargs)
    with torch.no_grad():  # an output layer of trained size, so the checks see a non-trivial map
        actor.net.rho[-1].weight.normal_(0.0, 1.0)
    return actor


class TestNeighbourSetActor:
    def test_keys_and_box(self):
        actor = small_actor()
        assert actor.in_keys == [OBS_KEY, SET_KEY, SHARE_KEY]
        assert ACTION_KEY in actor.out_keys
        out = actor(as_td(*set_inputs()))
        a = out[ACTION_KEY]
        assert a.shape == (4, 6, 3)
        assert ((a >= ACTION_LOW) & (a <= ACTION_HIGH)).all()
        big = actor(as_td(*(x * 1e3 for x in set_inputs())))[ACTION_KEY]  # saturated tanh
        assert ((big >= ACTION_LOW) & (big <= ACTION_HIGH)).all()

    def test_default_architecture(self):
        actor = make_neighbour_set_actor(32, 4)
        widths = [m.out_features for m in actor.net.rho if isinstance(m, nn.Linear)]
        assert widths == [256, 256, 3]
        assert [m.out_features for m in actor.net.phi if isinstance(m, nn.Linear)] == [64, 64]
        assert actor.net.rho[0].in_features == 32 + 2 * 64 + 2
        # the untrained actor plans near the box mid-point
        a = actor(as_td(*set_inputs(obs_dim=32, k=4)))[ACTION_KEY]
        mid = (ACTION_LOW + ACTION_HIGH) / 2
        assert (a - mid).abs().max() < 0.1 * (ACTION_HIGH - ACTION_LOW)
        tanh_actor = make_neighbour_set_actor(32, 4, num_cells=(8,), set_cells=(4,), activation_class=nn.Tanh)
        assert any(isinstance(m, nn.Tanh) for m in tanh_actor.net.rho)

    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_permutation_invariant(self, dtype):
        actor = small_actor().to(dtype)
        obs, neighbours, share = set_inputs(dtype=dtype)
        ref = actor(as_td(obs, neighbours, share))[ACTION_KEY]
        g = torch.Generator().manual_seed(1)
        for _ in range(5):
            perm = torch.randperm(neighbours.shape[-2], generator=g)
            out = actor(as_td(obs, neighbours[..., perm, :], share))[ACTION_KEY]
            torch.testing.assert_close(out, ref, rtol=0, atol=1e-6)
        # a different permutation per UAV as well
        keys = torch.rand(neighbours.shape[:-1], generator=g).argsort(-1)
        shuffled = neighbours.gather(-2, keys.unsqueeze(-1).expand_as(neighbours))
        torch.testing.assert_close(actor(as_td(obs, shuffled, share))[ACTION_KEY], ref, rtol=0, atol=1e-6)

    def test_absent_slots_do_not_matter(self):
        actor = small_actor()
        obs, neighbours, share = set_inputs()
        ref = actor(as_td(obs, neighbours, share))[ACTION_KEY]
        absent = neighbours[..., -1:] == 0
        for junk in (torch.randn_like(neighbours) * 100, torch.full_like(neighbours, float("nan"))):
            junk[..., -1] = 0.0  # still absent
            noisy = torch.where(absent, junk, neighbours)
            torch.testing.assert_close(actor(as_td(obs, noisy, share))[ACTION_KEY], ref, rtol=0, atol=1e-6)
        # extra absent slots (a larger k') change nothing either; the count keeps its scale 1 / k
        padded = torch.cat([neighbours, torch.zeros(*neighbours.shape[:-2], 3, 7)], -2)
        torch.testing.assert_close(actor(as_td(obs, padded, share))[ACTION_KEY], ref, rtol=0, atol=1e-6)

    @pytest.mark.parametrize("activation", [nn.ReLU, nn.Tanh])  # non-negative codes, and codes of either sign
    def test_pooling(self, activation):
        net = small_actor(activation_class=activation).net
        obs, neighbours, share = set_inputs(seed=2)
        pooled = net.pool(neighbours)
        codes = net.phi(neighbours)
        present = neighbours[..., -1] > 0.5
        for idx in [(0, 0), (1, 3), (3, 5)]:
            rows = codes[idx][present[idx]]
            if rows.shape[0] == 0:
                expected = torch.zeros(2 * net.code_dim + 1)
            else:
                expected = torch.cat([rows.mean(0), rows.amax(0), torch.tensor([rows.shape[0] / net.k])])
            torch.testing.assert_close(pooled[idx], expected)
        # documented: an empty set pools to zeros (mean, max and count)
        assert not present[:, 0].any() and (pooled[:, 0] == 0).all()

    def test_shared_parameters_equivariant_over_uavs(self):
        actor = small_actor()
        obs, neighbours, share = set_inputs()
        ref = actor(as_td(obs, neighbours, share))[ACTION_KEY]
        perm = torch.randperm(6, generator=torch.Generator().manual_seed(3))
        out = actor(as_td(obs[:, perm], neighbours[:, perm], share[:, perm]))[ACTION_KEY]
        torch.testing.assert_close(out, ref[:, perm], rtol=0, atol=1e-6)

    def test_gradients_finite(self):
        actor = small_actor()
        obs, neighbours, share = set_inputs()
        neighbours = torch.where(neighbours[..., -1:] == 0, torch.full_like(neighbours, float("nan")), neighbours)
        neighbours[..., -1] = torch.nan_to_num(neighbours[..., -1], nan=0.0)
        obs.requires_grad_(True)
        out = actor(as_td(obs, neighbours, share))
        out[ACTION_KEY].sum().backward()
        assert torch.isfinite(obs.grad).all() and obs.grad.abs().sum() > 0
        for name, p in actor.named_parameters():
            assert p.grad is not None and torch.isfinite(p.grad).all(), name
        assert any(p.grad.abs().sum() > 0 for p in actor.net.phi.parameters())

    def test_size_free_on_envs(self):
        actor = small_actor(obs_dim=uav_env(num_envs=1).observation_dim, k=4)
        params = [p.clone() for p in actor.parameters()]
        for n in (6, 24):
            env = transformed(num_envs=2, n_uavs=n, k=4, seed=n)
            td = env.rollout(3, actor)
            a = td[ACTION_KEY]
            assert a.shape == (2, 3, n, 3)
            assert ((a >= ACTION_LOW) & (a <= ACTION_HIGH)).all() and torch.isfinite(a).all()
            assert td["next", *SET_KEY][..., -1].sum() > 0
        assert all((p == q).all() for p, q in zip(params, actor.parameters()))

    def test_module_on_a_single_uav(self):
        actor = small_actor()
        obs, neighbours, share = set_inputs(n=1)
        a = actor(as_td(obs, torch.zeros_like(neighbours), share))[ACTION_KEY]
        assert a.shape == (4, 1, 3) and torch.isfinite(a).all()

    def test_custom_keys_and_box(self):
        actor = NeighbourSetActor(12, 5, num_cells=(8,), set_cells=(4,), observation_key="obs",
                                  neighbour_set_key="nbr", path_share_key="share", action_key="act",
                                  action_low=-1.0, action_high=1.0)
        obs, neighbours, share = set_inputs()
        out = actor(TensorDict({"obs": obs, "nbr": neighbours, "share": share}, [4]))
        assert out["act"].shape == (4, 6, 3) and (out["act"].abs() <= 1).all()

    @pytest.mark.parametrize(
        "kwargs, error, match",
        [
            (dict(observation_dim=0, k=4), ValueError, "observation_dim"),
            (dict(observation_dim=12, k=0), ValueError, "k"),
            (dict(observation_dim=12, k=4, set_cells=()), ValueError, "set_cells"),
            (dict(observation_dim=12, k=4, num_cells=(8, 0)), ValueError, r"num_cells\[1\]"),
            (dict(observation_dim=12, k=4, num_cells=256), TypeError, "num_cells"),
        ],
    )
    def test_bad_parameters(self, kwargs, error, match):
        with pytest.raises(error, match=match):
            NeighbourSetNet(**kwargs)

    def test_bad_inputs(self):
        net = NeighbourSetNet(12, 5, num_cells=(8,), set_cells=(4,))
        obs, neighbours, share = set_inputs()
        with pytest.raises(ValueError, match="observation"):
            net(obs[..., :5], neighbours, share)
        with pytest.raises(ValueError, match="neighbour set"):
            net(obs, neighbours[..., :6], share)
        with pytest.raises(ValueError, match="neighbour set"):
            net(obs, neighbours[:, :3], share)
        with pytest.raises(ValueError, match="path share"):
            net(obs, neighbours, share[..., :0])


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device (GPU check)")
def test_cpu_and_cuda_agree():
    td = scene(batch=(8,), n=16, seed=13)
    t = NeighbourSetTransform(k=4, radius=1.5)
    cpu = t(td.clone())
    gpu = t(td.to("cuda"))
    assert gpu[SET_KEY].is_cuda
    torch.testing.assert_close(gpu[SET_KEY].cpu(), cpu[SET_KEY], rtol=1e-5, atol=1e-5)
    actor = small_actor(obs_dim=12, k=4)
    obs = torch.randn(8, 16, 12, generator=torch.Generator().manual_seed(0))
    cpu.set(OBS_KEY, obs)
    gpu.set(OBS_KEY, obs.cuda())
    a_cpu = actor(cpu)[ACTION_KEY]
    a_gpu = actor.to("cuda")(gpu)[ACTION_KEY]
    torch.testing.assert_close(a_gpu.cpu(), a_cpu, rtol=1e-4, atol=1e-4)


# ---------------------------------------------------------------------- docs
@pytest.mark.parametrize("module", ["torchrl_ctfde.transforms.neighbour_set", "torchrl_ctfde.modules.set_actor"])
def test_docstring_examples(module):
    import doctest
    import importlib

    result = doctest.testmod(importlib.import_module(module),
                             optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    assert result.attempted > 0 and result.failed == 0
