"""Tests of UAVPathfindingEnv: specs, IFDS against a brute-force reference, rewards, collisions,
seeding, hazard redraws, resets, dynamics and bad input."""
import dataclasses
import math

import numpy as np
import pytest
import torch

from torchrl_ctfde.evaluation import reset_scene
from hypothesis import given, settings
from hypothesis import strategies as st
from torchrl.envs.utils import check_env_specs

from torchrl_ctfde.envs import (
    ACTION_HIGH,
    ACTION_LOW,
    PointMassConfig,
    PointMassDynamics,
    ScenarioConfig,
    UAVPathfindingEnv,
    ifds_velocity,
)
from torchrl_ctfde.envs.observation import scenario_observation
from torchrl_ctfde.envs.planning import swarm_ifds_command
from torchrl_ctfde.envs.scenario import sample_goals, sample_hazards, sample_starts


# ----------------------------------------------------------------------------- reference IFDS
def _obstacle_tangent(g, phi):
    """t_c = cos(phi) t1 + sin(phi) t2 in the obstacle's frame (t1, t2, n) of the reference IFDS."""
    gx, gy, gz = g
    if math.hypot(gx, gy) <= 1e-6 * np.linalg.norm(g):  # straight above / below: the limit from +x
        t1, t2 = np.array([0.0, -1.0, 0.0]), np.array([math.copysign(1.0, gz), 0.0, 0.0])
    else:
        t1 = np.array([gy, -gx, 0.0])
        t2 = np.array([gx * gz, gy * gz, -(gx * gx + gy * gy)])
        t1, t2 = t1 / np.linalg.norm(t1), t2 / np.linalg.norm(t2)
    return math.cos(phi) * t1 + math.sin(phi) * t2


def reference_ifds(p, goal, action, obstacles, *, v0=1.0, arrival=0.1, u_max=5.0, decay=8.0,
                   floor=0.0, eps=1e-6, clip=30.0, frame="obstacle"):
    """One UAV, Python loops over obstacles, explicit 3x3 matrices (the formulas of the paper).

    ``M_c = I - n n^T / (Gamma^(1/eta) n^T n) + t_c n^T / (Gamma^(1/tau) |t_c| |n|)``, with ``t_c``
    in the obstacle's frame (``frame="obstacle"``) or minus the world-frame ``kappa`` projected on
    the tangent plane (``frame="world"``). ``obstacles`` is a list of ``(centre, rho, velocity)``
    for the obstacles that act on the UAV.
    """
    p, goal = np.asarray(p, float), np.asarray(goal, float)
    psi, theta, phi = action
    d_goal = np.linalg.norm(p - goal)
    u = -v0 * (p - goal) / max(d_goal, arrival)
    if not obstacles:
        ubar = u
    else:
        gammas, flows = [], []
        for centre, rho, vel in obstacles:
            centre, vel = np.asarray(centre, float), np.asarray(vel, float)
            r = p - centre
            d = np.linalg.norm(r)
            gamma = max(d * d / (rho * rho), 1.0)
            n = 2 * r / (rho * rho)  # dGamma/dp
            s = d - rho
            if s >= 0:
                s = max(s, floor, eps)
            else:
                s = min(s, -eps)
            shape = math.exp(min(max(1 - 1 / (max(d_goal, eps) * s), -clip), clip))
            eta, tau = max(shape * psi, 1e-30), max(shape * theta, 1e-30)
            kappa = np.array([math.cos(phi), math.sin(phi), 0.0])
            nn = float(n @ n)
            if d > eps:
                nh = n / math.sqrt(nn)
                t = nh * float(nh @ kappa) - kappa if frame == "world" else _obstacle_tangent(r, phi)
            else:
                nh, t = np.zeros(3), -kappa
            tn = np.linalg.norm(t)
            M = np.eye(3)
            if d > eps:
                M -= np.outer(n, n) / (gamma ** (1 / eta) * nn)
                if tn > eps:
                    M += np.outer(t, n) / (gamma ** (1 / tau) * tn * math.sqrt(nn))
            v_eff = vel * math.exp(-gamma / decay)
            flows.append(M @ (u - v_eff) + v_eff)
            gammas.append(gamma)
        weights = []
        for c in range(len(obstacles)):
            w = 1.0
            gc = max(gammas[c] - 1, eps)
            for k in range(len(obstacles)):
                if k != c:
                    gk = max(gammas[k] - 1, eps)
                    w *= gk / (gk + gc)
            weights.append(w)
        weights = np.array(weights) / sum(weights)
        ubar = sum(w * f for w, f in zip(weights, flows))
    speed = np.linalg.norm(ubar)
    if speed > u_max:
        ubar = ubar * u_max / speed
    return ubar


def _random_scene(rng, B, n, C):
    p = rng.uniform(-3, 3, (B, n, 3))
    goal = rng.uniform(-3, 3, (B, n, 3))
    action = rng.uniform(0.1, 3.0, (B, n, 3))
    centres = rng.uniform(-3, 3, (B, n, C, 3))
    rho = rng.uniform(0.3, 0.9, (B, n, C))
    mask = rng.uniform(size=(B, n, C)) < 0.7
    vel = rng.normal(size=(B, n, C, 3)) * (rng.uniform(size=(B, n, C, 1)) < 0.5)
    return p, goal, action, centres, rho, mask, vel


@pytest.mark.parametrize("frame", ["obstacle", "world"])
@pytest.mark.parametrize("C", [1, 7])
@pytest.mark.parametrize("floor", [0.0, 0.4])
def test_ifds_matches_bruteforce_reference(floor, C, frame):
    """Single and several obstacles, static and moving, against the per-obstacle 3x3 matrices."""
    rng = np.random.default_rng(0)
    B, n = 6, 4
    p, goal, action, centres, rho, mask, vel = _random_scene(rng, B, n, C)
    if C == 1:
        mask[:] = True
    # a few UAVs straight above / below an obstacle centre: the pole of the obstacle frame
    centres[0, 0, 0] = p[0, 0] - np.array([0.0, 0.0, 1.5])
    centres[1, 1, 0] = p[1, 1] + np.array([0.0, 0.0, 1.2])
    mask[0, 0, 0] = mask[1, 1, 0] = True
    t = lambda x: torch.as_tensor(x, dtype=torch.float64)  # noqa: E731
    out = ifds_velocity(t(p), t(goal), t(action), t(centres), t(rho), torch.as_tensor(mask), t(vel),
                        surface_floor=floor, tangent_frame=frame)
    for b in range(B):
        for i in range(n):
            obstacles = [(centres[b, i, c], rho[b, i, c], vel[b, i, c]) for c in range(C) if mask[b, i, c]]
            ref = reference_ifds(p[b, i], goal[b, i], action[b, i], obstacles, floor=floor, frame=frame)
            np.testing.assert_allclose(out[b, i].numpy(), ref, rtol=1e-6, atol=1e-6)


def test_tangent_frame_checked():
    with pytest.raises(ValueError, match="tangent_frame must be one of"):
        ifds_velocity(torch.zeros(1, 3), torch.ones(1, 3), torch.ones(1, 3), torch.zeros(1, 1, 3), torch.ones(1, 1),
                      torch.ones(1, 1, dtype=torch.bool), tangent_frame="body")
    with pytest.raises(ValueError, match="tangent_frame must be one of"):
        ScenarioConfig(tangent_frame="global")
    with pytest.raises(ValueError, match="observation must be one of"):
        ScenarioConfig(observation="raw")
    assert ScenarioConfig().tangent_frame == "obstacle" and ScenarioConfig().observation == "relative"


def test_obstacle_frame_tangent_is_orthogonal_to_the_normal():
    """The tangential term of the obstacle frame moves along the surface: orthogonal to n, never zero."""
    from torchrl_ctfde.envs.ifds import ifds_flow

    g = torch.Generator().manual_seed(0)
    rel = torch.randn(200, 1, 3, generator=g, dtype=torch.float64)
    rel[:5, 0, :2] = 0.0  # straight above / below the centre
    rel = rel / rel.norm(dim=-1, keepdim=True) * (1.0 + torch.rand(200, 1, 1, generator=g, dtype=torch.float64))
    dist = rel.norm(dim=-1)
    u = torch.randn(200, 3, generator=g, dtype=torch.float64)
    u = u - rel[:, 0] * ((u * rel[:, 0]).sum(-1, keepdim=True).abs() / dist.square() + 0.5)  # n.u < 0
    phi = 0.1 + 2.9 * torch.rand(200, 1, generator=g, dtype=torch.float64)
    # psi -> 0: Gamma^(-1/eta) = 0, no normal term; only the tangential one is left
    action = torch.cat([torch.full((200, 1), 1e-9, dtype=torch.float64), torch.ones(200, 1, dtype=torch.float64), phi], -1)
    ubar = ifds_flow(u, torch.full((200, 1), 5.0, dtype=torch.float64), action, rel, dist, dist / 2,
                     torch.ones(200, 1, dtype=torch.bool), u_max=1e9)
    tangential = ubar - u
    nh = rel[:, 0] / dist
    torch.testing.assert_close((tangential * nh).sum(-1), torch.zeros(200, dtype=torch.float64), atol=1e-9, rtol=0)
    assert bool((tangential.norm(dim=-1) > 1e-3).all())


def _random_swarms(seed: int, span: float):
    """Three seeded swarms of five UAVs and four hazard slots (some empty) in a ``span``-wide cube at 2 m."""
    g = torch.Generator().manual_seed(seed)
    p = torch.rand(3, 5, 3, generator=g) * span - span / 2 + torch.tensor([0.0, 0.0, 2.0])
    v = torch.rand(3, 5, 3, generator=g) - 0.5
    a = 0.1 + 2.9 * torch.rand(3, 5, 3, generator=g)
    hz = torch.rand(3, 4, 3, generator=g) * span - span / 2 + torch.tensor([0.0, 0.0, 2.0])
    return p, v, a, hz, torch.rand(3, 4, generator=g) > 0.2


def test_swarm_command_per_hazard_radius():
    cfg = ScenarioConfig()
    p, v, a, hz, mask = _random_swarms(4, 4.0)
    default = swarm_ifds_command(cfg, p, v, p + 2, a, hz, mask)[0]
    same = swarm_ifds_command(cfg, p, v, p + 2, a, hz, mask, hazard_radius=torch.full((3, 4), cfg.rho_o))[0]
    torch.testing.assert_close(same, default, rtol=0, atol=0)
    # every hazard at 0.6: the same as a scenario whose rho_o is 0.6
    wide = ScenarioConfig(rho_o=0.6)
    torch.testing.assert_close(
        swarm_ifds_command(cfg, p, v, p + 2, a, hz, mask, hazard_radius=torch.full((3, 4), 0.6))[0],
        swarm_ifds_command(wide, p, v, p + 2, a, hz, mask)[0],
    )


def test_scenario_constants_are_pinned():
    """The paper's and our scenario constants and the action box: a change to any of them fails here."""
    assert dataclasses.asdict(ScenarioConfig()) == {
        "rho_u": 0.2, "rho_o": 0.5, "d_nei": 2.0, "d_thr": 0.4, "d_com": 0.5, "r_a": 0.3, "r_in": 1.0, "r_b": 3.0,
        "r_c": 0.5, "le_min": 0.02, "h_min": 0.5, "h_max": 3.5, "le_total": 30.0, "dt": 0.1, "v0": 1.0, "u_max": 5.0,
        "velocity_decay": 8.0, "surface_floor": 0.4, "world_low": (-5.0, -5.0, 0.0), "world_high": (5.0, 5.0, 4.0),
        "start_x": (-4.5, -3.5), "target_x": (3.5, 4.5), "hazard_x": (-3.0, 3.0), "spawn_margin": 0.1,
        "hazard_candidates": 16, "goal_spacing": 0.9, "tangent_frame": "obstacle", "observation": "relative",
        "ifds_margin": 0.0,
    }
    cfg = ScenarioConfig(ifds_margin=0.05)
    assert math.isclose(cfg.rho_ij, 0.4) and math.isclose(cfg.rho_ik, 0.7)  # contact radii: the margin leaves them
    assert (ACTION_LOW, ACTION_HIGH) == (0.1, 3.0)


def test_ifds_margin_plans_around_spheres_grown_by_it():
    """``ifds_margin=m`` plans exactly as a scene whose UAV and hazard radii are ``m / 2`` larger
    (``2 rho_u + m``, ``rho_u + rho_o + m``), and moves the plan where an obstacle is near."""
    m = 0.1
    p, v, a, hz, mask = _random_swarms(5, 3.0)
    margin = swarm_ifds_command(ScenarioConfig(ifds_margin=m), p, v, p + 2, a, hz, mask)[0]
    grown = swarm_ifds_command(ScenarioConfig(rho_u=0.2 + m / 2, rho_o=0.5 + m / 2), p, v, p + 2, a, hz, mask)[0]
    torch.testing.assert_close(margin, grown)
    plain = swarm_ifds_command(ScenarioConfig(), p, v, p + 2, a, hz, mask)[0]
    assert (margin - plain).norm(dim=-1).max() > 1e-3
    # per-hazard radii are grown too
    r = torch.full((3, 4), 0.6)
    torch.testing.assert_close(
        swarm_ifds_command(ScenarioConfig(ifds_margin=m), p, v, p + 2, a, hz, mask, hazard_radius=r)[0],
        swarm_ifds_command(ScenarioConfig(rho_u=0.2 + m / 2), p, v, p + 2, a, hz, mask, hazard_radius=r + m / 2)[0],
    )


def test_ifds_margin_keeps_uavs_off_and_contacts_stay_at_the_contact_radius():
    """A UAV with weak repulsion (psi 0.1) flying past a hazard just off its line: the margin keeps it
    about ``m`` farther off, and the env counts contact onsets at ``rho_ik`` whatever the margin
    (brute force from positions). With the literal eq. (9.1) (``surface_floor=0``) it grazes the
    hazard twice without a margin and not at all with ``m = 0.1``."""
    start = torch.tensor([[-2.0, 0.0, 2.0], [0.0, 4.0, 2.0]])
    goal = torch.tensor([[3.0, 0.0, 2.0], [0.0, 4.0, 2.0]])
    hazard = torch.tensor([[[0.0, 0.05, 2.0]]])
    closest, contacts = {}, {}
    for floor in (0.0, 0.4):
        for margin in (0.0, 0.1):
            env = UAVPathfindingEnv(num_envs=1, n_uavs=2, n_targets=1, n_hazards=(1, 1), seed=0, change_interval=1000,
                                    scenario=ScenarioConfig(ifds_margin=margin, surface_floor=floor))
            rho = env.scenario.rho_ik
            td = reset_scene(env, start=start, goal=goal, hazard_position=hazard)
            d = []
            for _ in range(60):
                td = env.step(td.set(("agents", "action"), torch.tensor([[[0.1, 1.0, 1.0]] * 2])))["next"]
                d.append(float((td["agents", "position"][0, 0] - hazard[0, 0]).norm()))
            onsets = sum(1 for t in range(len(d)) if d[t] < rho and (t == 0 or d[t - 1] >= rho))
            contacts[floor, margin] = int(td["agents", "info", "collisions"][0, 0, 0])
            assert contacts[floor, margin] == onsets
            closest[floor, margin] = min(d)
    assert contacts[0.0, 0.0] >= 1 and contacts[0.0, 0.1] == 0
    assert closest[0.0, 0.1] >= 0.7
    for floor in (0.0, 0.4):
        assert closest[floor, 0.1] >= closest[floor, 0.0] + 0.09


def test_ifds_float32_close_to_reference():
    rng = np.random.default_rng(1)
    p, goal, action, centres, rho, mask, vel = _random_scene(rng, 4, 3, 5)
    t = lambda x: torch.as_tensor(x, dtype=torch.float32)  # noqa: E731
    out = ifds_velocity(t(p), t(goal), t(action), t(centres), t(rho), torch.as_tensor(mask), t(vel))
    for b in range(4):
        for i in range(3):
            obstacles = [(centres[b, i, c], rho[b, i, c], vel[b, i, c]) for c in range(5) if mask[b, i, c]]
            np.testing.assert_allclose(out[b, i].numpy(), reference_ifds(p[b, i], goal[b, i], action[b, i], obstacles),
                                       rtol=1e-3, atol=1e-4)


def test_ifds_without_obstacles_is_goal_flow():
    p = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    goal = torch.tensor([[3.0, 4.0, 1.0], [0.05, 0.0, 1.0]])
    u = ifds_velocity(p, goal, torch.ones(2, 3), torch.zeros(2, 1, 3), torch.ones(2, 1), torch.zeros(2, 1, dtype=torch.bool))
    torch.testing.assert_close(u[0], torch.tensor([0.6, 0.8, 0.0]))
    # inside the arrival radius the step lands on the goal: p + u dt = goal
    torch.testing.assert_close(p[1] + 0.1 * u[1], goal[1])


def test_ifds_deflects_around_hazard_ahead():
    p = torch.tensor([[0.0, 0.0, 2.0]])
    goal = torch.tensor([[6.0, 0.0, 2.0]])
    centre = torch.tensor([[[1.2, 0.0, 2.0]]])
    args = (p, goal, torch.tensor([[2.0, 2.0, math.pi / 2]]), centre, torch.full((1, 1), 0.7),
            torch.ones(1, 1, dtype=torch.bool))
    u = ifds_velocity(*args, surface_floor=0.4, tangent_frame="world")
    assert u[0, 0] < 0.9  # slowed toward the hazard
    assert u[0, 1] > 0.05  # phi = pi/2: kappa = +y, passes on the +y side
    u = ifds_velocity(*args, surface_floor=0.4)
    assert u[0, 0] < 0.9
    # obstacle frame, g = (-1.2, 0, 0): t1 = +y, t2 = -z; phi = pi/2 is t2, and the flow into the
    # obstacle (n.u < 0) turns along -t2: over the top
    assert u[0, 2] > 0.05 and abs(u[0, 1]) < 1e-6


@pytest.mark.parametrize("frame", ["obstacle", "world"])
def test_dead_ahead_hazard_passed_for_every_phi(frame):
    """UAV at (0, 0, 2), goal (6, 0, 2), hazard of radius 0.9 at (3, 0, 2): the obstacle frame passes it
    without entering for every action of a grid over the box; the world frame stalls for phi >= 2.5."""
    from torchrl_ctfde.envs.planning import swarm_ifds_command

    cfg = ScenarioConfig(rho_o=0.9, tangent_frame=frame)
    box = torch.linspace(0.1, 3.0, 5)
    actions = torch.cartesian_prod(box, box, torch.linspace(0.1, 3.0, 30))  # 750 (psi, theta, phi)
    n = actions.shape[0]
    p = torch.tensor([0.0, 0.0, 2.0]).repeat(n, 1, 1)
    goal = torch.tensor([6.0, 0.0, 2.0]).expand(n, 1, 3)
    hazard = torch.tensor([3.0, 0.0, 2.0]).expand(n, 1, 3)
    closest = torch.full((n,), math.inf)
    for _ in range(400):
        p, _, _ = swarm_ifds_command(cfg, p, torch.zeros_like(p), goal, actions[:, None], hazard,
                                     torch.ones(n, 1, dtype=torch.bool))
        closest = torch.minimum(closest, (p - hazard)[:, 0].norm(dim=-1))
    arrived = (p - goal)[:, 0].norm(dim=-1) < cfg.d_com
    if frame == "obstacle":
        assert bool(arrived.all())
        assert bool((closest >= cfg.rho_ik).all())  # never inside the contact radius 0.2 + 0.9
    else:
        stalled = actions[~arrived, 2]
        assert stalled.numel() > 0 and bool((stalled >= 2.2).all())


finite = st.floats(-2.0, 2.0, allow_nan=False, width=32)


@settings(max_examples=200, deadline=None)
@given(
    p=st.tuples(finite, finite, finite),
    goal_offset=st.sampled_from([0.0, 1e-7, 1e-3, 0.05, 1.0]),
    surface=st.sampled_from([-0.7, -0.3, -1e-7, 0.0, 1e-7, 1e-4, 0.2]),
    coincident=st.booleans(),
    action=st.tuples(st.floats(0.1, 3.0), st.floats(0.1, 3.0), st.floats(0.1, 3.0)),
    floor=st.sampled_from([0.0, 0.4]),
)
def test_ifds_finite_on_degenerate_geometry(p, goal_offset, surface, coincident, action, floor):
    """At the goal, on/inside a surface, at an obstacle centre, coincident UAVs: always finite."""
    p = torch.tensor([p])
    goal = p + torch.tensor([[goal_offset, 0.0, 0.0]])
    rho = 0.7
    # hazard whose surface is at signed distance `surface` from the UAV (|surface| < rho -> inside)
    direction = torch.tensor([[0.6, 0.0, 0.8]])
    hazard = p - direction * (rho + surface)
    uav = p.clone() if coincident else p + torch.tensor([[0.0, 0.4, 0.0]])
    centres = torch.stack([hazard, uav, p], 1)  # third obstacle sits exactly on the UAV
    radii = torch.tensor([[rho, 0.4, 0.4]])
    vel = torch.randn(1, 3, 3)
    u = ifds_velocity(p, goal, torch.tensor([action]), centres, radii, torch.ones(1, 3, dtype=torch.bool), vel,
                      surface_floor=floor)
    assert torch.isfinite(u).all()
    assert u.norm() <= 5.0 + 1e-4


# ----------------------------------------------------------------------------- specs
@pytest.mark.parametrize("mode", ["ctpde", "ctfde"])
@pytest.mark.parametrize("dynamics", ["kinematic", "point_mass"])
@pytest.mark.parametrize("num_envs", [1, 64])
def test_check_env_specs(mode, dynamics, num_envs):
    env = UAVPathfindingEnv(num_envs=num_envs, mode=mode, dynamics=dynamics, seed=0)
    check_env_specs(env)


def test_keys_and_shapes():
    env = UAVPathfindingEnv(num_envs=3, n_uavs=5, n_targets=2, n_hazards=(3, 5), seed=0)
    td = env.rollout(4)
    assert td["agents", "observation"].shape == (3, 4, 5, env.observation_dim)
    assert env.observation_dim == 12 + 4 * 5
    assert td["next", "agents", "reward"].shape == (3, 4, 5, 1)
    assert td["next", "agents", "info", "collisions"].shape == (3, 4, 5, 1)
    assert td["hazards", "position"].shape == (3, 4, 5, 3)
    assert td["targets", "position"].shape == (3, 4, 2, 3)
    assert td["next", "done"].shape == (3, 4, 1)
    for key in ["observation", "position", "velocity", "goal", "start"]:
        assert torch.isfinite(td["next", "agents", key]).all()
    assert env.full_action_spec["agents", "action"].space.low.min() == pytest.approx(0.1)


# ----------------------------------------------------------------------------- rewards and collisions
def test_reward_matches_paper_formulas_hand_built():
    cfg = ScenarioConfig(surface_floor=0.4)
    env = UAVPathfindingEnv(num_envs=1, n_uavs=3, n_targets=2, n_hazards=(1, 2), scenario=cfg, seed=0)
    # UAVs 0 and 1 start 0.3 apart: in contact (< 2 rho_u = 0.4)
    start = torch.tensor([[-4.0, 0.0, 2.0], [-4.0, 0.3, 2.0], [3.8, 2.0, 2.0]])
    goal = torch.tensor([[4.0, 0.0, 2.0], [4.0, 0.3, 2.0], [4.0, 2.0, 2.0]])
    # hazard 0.9 ahead of UAV 0 (inside its threat zone 0.7 + 0.4), hazard 2 far away
    hazards = torch.tensor([[[-3.1, -0.2, 2.0], [0.0, -4.0, 2.0]]])
    td = reset_scene(env, start=start, goal=goal, hazard_position=hazards)
    action = torch.full((1, 3, 3), 1.0)
    out = env.step(td.set(("agents", "action"), action))
    nxt = out["next"]
    pos = nxt["agents", "position"][0].double()
    rew = nxt["agents", "reward"][0, :, 0].double()
    hz = hazards[0].double()
    expected = []
    for i in range(3):
        d_goal = (pos[i] - goal[i]).norm().item()
        d0 = (start[i] - goal[i]).norm().item()
        r = -d_goal / d0 + (cfg.r_b if d_goal < cfg.d_com else 0.0)  # eq. (15)
        for k in range(2):  # eq. (10)
            d = (pos[i] - hz[k]).norm().item()
            if d < cfg.rho_ik + cfg.d_thr:
                r += (d - (cfg.rho_ik + cfg.d_thr)) / cfg.rho_ik - cfg.r_a
            if d < cfg.rho_ik:  # in contact: the authors' in-obstacle term
                r += (d - cfg.rho_ik) / cfg.rho_ik - cfg.r_in
        for j in range(3):  # eq. (11)
            if j != i:
                d = (pos[i] - pos[j]).norm().item()
                if d < cfg.rho_ij + cfg.d_thr:
                    r += (d - (cfg.rho_ij + cfg.d_thr)) / cfg.rho_ij - cfg.r_a
                if d < cfg.rho_ij:
                    r += (d - cfg.rho_ij) / cfg.rho_ij - cfg.r_in
        seg = (pos[i] - start[i].double()).norm().item()
        z = pos[i, 2].item()
        violated = (seg < cfg.le_min and d_goal >= cfg.d_com) or not (cfg.h_min <= z <= cfg.h_max) or seg > cfg.le_total
        r += -cfg.r_c if violated else 0.0  # r_con
        expected.append(r)
    torch.testing.assert_close(rew, torch.tensor(expected, dtype=torch.float64), rtol=1e-5, atol=1e-5)
    # UAV 0 is in a hazard's threat zone and in contact with UAV 1: all three terms present
    assert (pos[0] - pos[1]).norm() < cfg.rho_ij
    assert expected[0] < -(1 + 2 * cfg.r_a + cfg.r_in)
    # UAV 2 starts 0.2 from its goal: reached on step one, bonus paid once, then parked at 0
    assert nxt["agents", "info", "reached"][0, 2, 0]
    assert rew[2] > cfg.r_b - 1.0  # bonus minus d/d0 = 0.1/0.2
    out2 = env.step(nxt.set(("agents", "action"), action))
    assert out2["next", "agents", "reward"][0, 2, 0] == 0
    torch.testing.assert_close(out2["next", "agents", "position"][0, 2], nxt["agents", "position"][0, 2])


def test_constraint_penalty_altitude_and_budget():
    cfg = ScenarioConfig(le_total=0.15)
    env = UAVPathfindingEnv(num_envs=1, n_uavs=2, n_targets=1, n_hazards=(0, 1), scenario=cfg, seed=0)
    start = torch.tensor([[-4.0, -2.0, 0.2], [-4.0, 2.0, 2.0]])  # UAV 0 below h_min
    goal = torch.tensor([[4.0, -2.0, 0.2], [4.0, 2.0, 2.0]])
    td = reset_scene(env, start=start, goal=goal)
    a = torch.full((1, 2, 3), 1.0)
    nxt = env.step(td.set(("agents", "action"), a))["next"]
    assert nxt["agents", "info", "violation"][0, :, 0].tolist() == [True, False]
    nxt = env.step(nxt.set(("agents", "action"), a))["next"]  # 0.2 flown > le_total = 0.15
    assert nxt["agents", "info", "violation"][0, :, 0].tolist() == [True, True]
    d = (nxt["agents", "position"][0] - goal).norm(dim=-1)
    d0 = (start - goal).norm(dim=-1)
    torch.testing.assert_close(nxt["agents", "reward"][0, :, 0], -d / d0 - cfg.r_c)


def test_collision_counts_hand_built():
    """Entering a hazard and touching a neighbour are counted once per contact onset."""
    env = UAVPathfindingEnv(num_envs=1, n_uavs=3, n_targets=1, n_hazards=(1, 1), seed=0,
                            scenario=ScenarioConfig(surface_floor=0.0))
    rho_ik = env.scenario.rho_ik
    # UAV 0 flies straight into a hazard that is just ahead (low psi: weak repulsion)
    start = torch.tensor([[-2.0, 0.0, 2.0], [0.0, 3.0, 2.0], [0.0, 3.35, 2.0]])
    goal = torch.tensor([[4.0, 0.0, 2.0], [0.0, 3.0, 2.0], [0.0, 3.35, 2.0]])
    hazard = torch.tensor([[[-2.0 + rho_ik + 0.05, 0.0, 2.0]]])
    td = reset_scene(env, start=start, goal=goal, hazard_position=hazard)
    # UAVs 1 and 2 start 0.35 apart (< 2 rho_u = 0.4): in contact from the start, not an onset
    assert env._contact_u[0, 1, 2]
    a = torch.full((1, 3, 3), 0.1)
    counts, inside = [], []
    for _ in range(6):
        td = env.step(td.set(("agents", "action"), a))["next"]
        counts.append(td["agents", "info", "collisions"][0, :, 0].tolist())
        p = td["agents", "position"][0, 0]
        inside.append((p - hazard[0, 0]).norm().item() < rho_ik)
    assert any(inside)
    # the brute-force count of onsets for UAV 0
    onsets = sum(1 for t in range(len(inside)) if inside[t] and (t == 0 or not inside[t - 1]))
    assert counts[-1][0] == onsets >= 1
    assert counts[-1][1] == counts[-1][2] == 0  # parked in contact, never re-entered


def test_one_uav_contact_adds_one_to_co():
    """Two UAVs flying into each other: each sees its contact onset, the swarm's Co. grows by 1."""
    env = UAVPathfindingEnv(num_envs=1, n_uavs=3, n_targets=1, n_hazards=(1, 1), seed=0,
                            scenario=ScenarioConfig(surface_floor=0.0))
    start = torch.tensor([[-1.0, 0.0, 2.0], [1.0, 0.0, 2.0], [0.0, 4.0, 2.0]])
    goal = torch.tensor([[3.0, 0.0, 2.0], [-3.0, 0.0, 2.0], [0.0, 4.0, 2.0]])
    td = reset_scene(env, start=start, goal=goal)
    flags, co, touching = [], [], []
    for _ in range(12):
        td = env.step(td.set(("agents", "action"), torch.full((1, 3, 3), 0.1)))["next"]
        flags.append(td["agents", "info", "collision"][0, :, 0].clone())
        co.append(int(td["agents", "info", "collisions"].sum()))
        pos = td["agents", "position"][0]
        touching.append(bool((pos[0] - pos[1]).norm() < env.scenario.rho_ij))
    onsets = [t for t in range(len(touching)) if touching[t] and (t == 0 or not touching[t - 1])]
    assert onsets, "the two UAVs never touched"
    first = onsets[0]
    assert flags[first].tolist() == [1, 1, 0]  # both UAVs of the pair see their onset
    assert co[first] == 1  # one pair contact is one collision
    assert co[-1] == len(onsets)  # and every later onset of the pair adds one more


def test_ifds_finite_fuzz_1e5_states():
    """10^5 swarm states with the degenerate cases mixed in, both tangent frames: always finite."""
    g = torch.Generator().manual_seed(7)
    B, n, K = 25_000, 4, 2  # 100,000 UAV states per frame and planning mode
    p = torch.rand(B, n, 3, generator=g) * torch.tensor([8.0, 8.0, 3.0]) - torch.tensor([4.0, 4.0, -0.5])
    hz = torch.rand(B, K, 3, generator=g) * torch.tensor([8.0, 8.0, 3.0]) - torch.tensor([4.0, 4.0, -0.5])
    goal = p + torch.randn(B, n, 3, generator=g) * 3
    kind = torch.randint(0, 7, (B,), generator=g)
    up = torch.tensor([0.0, 0.0, 1.0])
    hz[kind == 0, 0] = p[kind == 0, 0] - 1.5 * up  # straight above a centre
    hz[kind == 1, 0] = p[kind == 1, 0] + 0.71 * up  # straight below, on the surface (rho_ik = 0.7)
    surface = torch.nn.functional.normalize(torch.randn(B, 3, generator=g), dim=-1) * 0.7
    hz[kind == 2, 0] = p[kind == 2, 0] + surface[kind == 2]  # exactly on the surface
    hz[kind == 3, 0] = p[kind == 3, 0] + 0.3 * surface[kind == 3]  # inside a hazard
    goal[kind == 4, 0] = p[kind == 4, 0]  # at the goal
    p[kind == 5, 1] = p[kind == 5, 0]  # coincident UAVs
    hz[kind == 6, 0] = p[kind == 6, 0]  # UAV at a hazard centre
    v = torch.randn(B, n, 3, generator=g)
    a = 0.1 + 2.9 * torch.rand(B, n, 3, generator=g)
    mask = torch.ones(B, K, dtype=torch.bool)
    for frame in ("obstacle", "world"):
        cfg = ScenarioConfig(tangent_frame=frame)
        for local in (True, False):
            cmd, ubar, _ = swarm_ifds_command(cfg, p, v, goal, a, hz, mask, local=local)
            assert bool(torch.isfinite(cmd).all()) and bool(torch.isfinite(ubar).all())
            assert float(ubar.norm(dim=-1).max()) <= cfg.u_max + 1e-4
    for layout in ("relative", "absolute"):
        cfg = ScenarioConfig(observation=layout)
        z = scenario_observation(cfg, p, p, goal, v, hz, mask, 5)
        assert bool(torch.isfinite(z).all())


def test_seeded_instances_replay_like_a_single_env():
    """Env b of a batch reset to seed s flies exactly UAVPathfindingEnv(num_envs=1, seed=s), redraws included."""
    from tensordict import TensorDict
    from torchrl_ctfde.envs import make_uav_env
    from torchrl_ctfde.planners import FixedIFDSPolicy

    seeds = [11, 12, 11, 13]
    env = UAVPathfindingEnv(num_envs=4, change_interval=5, seed=0)
    td = env.reset(TensorDict({"instance_seed": torch.tensor(seeds)}, batch_size=[4]), set_state=True)
    assert td["instance_seed"].tolist() == seeds
    batch = env.rollout(60, FixedIFDSPolicy(), tensordict=td, auto_reset=False, break_when_any_done=False)
    for b, seed in enumerate(seeds):
        alone = UAVPathfindingEnv(num_envs=1, change_interval=5, seed=seed).rollout(
            60, FixedIFDSPolicy(), break_when_any_done=False)
        for key in (("next", "agents", "position"), ("hazards", "position"), ("hazards", "mask")):
            torch.testing.assert_close(batch[key][b], alone[key][0], rtol=0, atol=0)
    # a plain reset goes back to the env's own generator
    assert env.reset()["instance_seed"].tolist() == [-1] * 4
    # through a transform: the mean-field env sees the same scene
    menv = make_uav_env(num_envs=4, change_interval=5, seed=0)
    mtd = menv.reset(TensorDict({"instance_seed": torch.tensor(seeds)}, batch_size=[4]), set_state=True)
    torch.testing.assert_close(mtd["agents", "start"], batch["agents", "start"][:, 0], rtol=0, atol=0)
    assert mtd["agents", "observation"].shape[-1] == 2 * env.observation_dim + 1


def test_seeded_instances_bad_input():
    from tensordict import TensorDict

    env = UAVPathfindingEnv(num_envs=2, seed=0)
    with pytest.raises(ValueError, match="needs an 'instance_seed'"):
        env.reset(TensorDict({}, batch_size=[2]), set_state=True)
    with pytest.raises(ValueError, match="one integer seed per env"):
        env.reset(TensorDict({"instance_seed": torch.tensor([1.0, 2.0])}, batch_size=[2]), set_state=True)
    with pytest.raises(ValueError, match="instance_seed must be >= 0"):
        env.reset(TensorDict({"instance_seed": torch.tensor([1, -3])}, batch_size=[2]), set_state=True)


# ----------------------------------------------------------------------------- episodes
def test_same_seed_same_trajectory_and_different_seed_differs():
    def run(seed):
        env = UAVPathfindingEnv(num_envs=4, change_interval=3, seed=seed)
        torch.manual_seed(123)
        return env.rollout(20)

    a, b, c = run(7), run(7), run(8)
    torch.testing.assert_close(a["next", "agents", "position"], b["next", "agents", "position"])
    torch.testing.assert_close(a["next", "hazards", "position"], b["next", "hazards", "position"])
    assert not torch.allclose(a["agents", "start"], c["agents", "start"])


@pytest.mark.slow  # inductor + C++ wrapper compile, about a minute: python -m pytest -m slow
def test_compiled_transition_matches_eager():
    def run(compiled):
        env = UAVPathfindingEnv(num_envs=3, change_interval=4, seed=5, compile_transition=compiled)
        torch.manual_seed(0)
        return env.rollout(12, break_when_any_done=False)

    eager, compiled = run(False), run(True)
    for key in (("agents", "position"), ("agents", "reward"), ("agents", "observation"), ("agents", "info", "collisions")):
        torch.testing.assert_close(compiled["next", *key], eager["next", *key], rtol=1e-4, atol=1e-4)


def test_hazards_redraw_every_interval_and_never_enclose_uavs():
    env = UAVPathfindingEnv(num_envs=32, n_uavs=8, n_targets=4, change_interval=2, seed=3)
    td = env.rollout(40, break_when_any_done=False)
    hp = td["next", "hazards", "position"]
    changed = (hp[:, 1:] != hp[:, :-1]).any(-1).any(-1).any(0)
    # positions change exactly on the redraw steps (every 2 steps)
    assert changed[0::2].all() and not changed[1::2].any()
    # new hazards: clear of every UAV at the moment they appear
    mask = td["next", "hazards", "mask"][..., 0]
    pos = td["next", "agents", "position"]
    d = (pos.unsqueeze(-2) - hp.unsqueeze(-3)).norm(dim=-1)  # [B, T, n, K]
    clearance = env.scenario.rho_ik + env.scenario.spawn_margin
    assert (d[:, 1::2] >= clearance - 1e-5)[mask[:, 1::2].unsqueeze(-2).expand_as(d[:, 1::2])].all()
    counts = mask.sum(-1)
    assert counts.min() >= 0 and counts.max() <= 5


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n_uavs=st.integers(1, 24), k=st.integers(1, 5))
def test_sampled_hazards_never_enclose_a_uav_property(seed, n_uavs, k):
    cfg = ScenarioConfig()
    gen = torch.Generator().manual_seed(seed)
    uavs = torch.rand(16, n_uavs, 3, generator=gen) * torch.tensor([6.0, 8.0, 2.0]) + torch.tensor([-3.0, -4.0, 1.0])
    goals = torch.rand(16, n_uavs, 3, generator=gen) * 2
    centres, mask = sample_hazards(cfg, 16, (k, k), uavs, goals, gen)
    d = torch.cdist(centres, torch.cat([uavs, goals], 1))
    assert (d >= cfg.rho_u + cfg.rho_o + cfg.spawn_margin - 1e-6)[mask].all()
    assert not mask[:, k:].any()


@pytest.mark.parametrize("n_uavs,n_targets", [(1, 1), (6, 4), (12, 4), (48, 4)])
def test_starts_and_goals_are_separated(n_uavs, n_targets):
    cfg = ScenarioConfig()
    gen = torch.Generator().manual_seed(0)
    s = sample_starts(cfg, 8, n_uavs, gen, "cpu")
    targets, goals, assign = sample_goals(cfg, 8, n_uavs, n_targets, gen, "cpu")
    off = ~torch.eye(n_uavs, dtype=torch.bool)
    if n_uavs > 1:
        assert torch.cdist(s, s)[:, off].min() > 2 * cfg.rho_u
        d = torch.cdist(goals, goals)
        same = (assign.unsqueeze(-1) == assign.unsqueeze(-2)) & off
        assert d[same].min() > cfg.goal_spacing - 1e-4 if same.any() else True
        assert d[:, off].min() > 2 * cfg.rho_u  # parked UAVs never touch
    lo, hi = torch.tensor(cfg.world_low), torch.tensor(cfg.world_high)
    assert ((goals >= lo) & (goals <= hi)).all() and ((s >= lo) & (s <= hi)).all()
    # every target area is used
    assert all(len(torch.unique(a)) == n_targets for a in assign)


def test_termination_truncation_and_partial_reset():
    env = UAVPathfindingEnv(num_envs=3, n_uavs=2, n_targets=1, n_hazards=(0, 1), max_steps=5, seed=0)
    start = torch.tensor([[-4.0, -1.0, 2.0], [-4.0, 1.0, 2.0]])
    td = reset_scene(env, start=start.expand(3, 2, 3), goal=start + torch.tensor([0.3, 0.0, 0.0]))
    td = env.step(td.set(("agents", "action"), torch.ones(3, 2, 3)))["next"]
    assert td["terminated"].all() and td["agents", "terminated"].all()
    env2 = UAVPathfindingEnv(num_envs=3, n_uavs=2, n_targets=1, max_steps=5, seed=0)
    td = env2.rollout(5, break_when_any_done=False)
    assert td["next", "truncated"][:, -1].all() and not td["next", "truncated"][:, :-1].any()
    # partial reset: only env 1 gets a new instance
    before = env2._start.clone()
    reset_td = env2.full_done_spec.zero()
    reset_td.set("_reset", torch.tensor([[False], [True], [False]]))
    out = env2.reset(reset_td)
    assert torch.equal(env2._start[0], before[0]) and torch.equal(env2._start[2], before[2])
    assert not torch.equal(env2._start[1], before[1])
    assert env2._steps.tolist() == [5, 0, 5]
    assert not out["done"][1]


def test_ctfde_ignores_far_uavs_ctpde_does_not():
    start = torch.tensor([[-4.0, 0.0, 2.0], [-4.0, 2.5, 2.0]])  # 2.5 apart > d_nei = 2
    goal = torch.tensor([[4.0, 2.5, 2.0], [4.0, 0.0, 2.0]])  # crossing paths

    def first_step(mode):
        env = UAVPathfindingEnv(num_envs=1, n_uavs=2, n_targets=1, n_hazards=(0, 1), mode=mode, seed=0)
        td = reset_scene(env, start=start, goal=goal)
        return env.step(td.set(("agents", "action"), torch.full((1, 2, 3), 3.0)))["next", "agents", "position"]

    p_pde, p_fde = first_step("ctpde"), first_step("ctfde")
    free = start + 0.1 * (goal - start) / (goal - start).norm(dim=-1, keepdim=True)
    torch.testing.assert_close(p_fde[0], free)  # beyond d_nei: pure goal flow
    assert not torch.allclose(p_pde[0], free)  # the centralised planner sees every UAV


def test_planner_dropout_falls_back_to_local_sensing():
    start = torch.tensor([[-4.0, 0.0, 2.0], [-4.0, 2.5, 2.0]])
    goal = torch.tensor([[4.0, 2.5, 2.0], [4.0, 0.0, 2.0]])
    env = UAVPathfindingEnv(num_envs=1, n_uavs=2, n_targets=1, n_hazards=(0, 1), planner_dropout=1.0, seed=0)
    td = reset_scene(env, start=start, goal=goal)
    p = env.step(td.set(("agents", "action"), torch.full((1, 2, 3), 3.0)))["next", "agents", "position"]
    free = start + 0.1 * (goal - start) / (goal - start).norm(dim=-1, keepdim=True)
    torch.testing.assert_close(p[0], free)


def test_fixed_ifds_reaches_targets():
    env = UAVPathfindingEnv(num_envs=16, n_uavs=6, n_targets=4, seed=0, max_steps=400)
    td = env.reset()
    for _ in range(400):
        td = env.step(td.set(("agents", "action"), torch.full((16, 6, 3), 1.55)))["next"]
        if td["done"].all():
            break
    assert td["agents", "info", "reached"].float().mean() > 0.95


# ----------------------------------------------------------------------------- dynamics
def test_point_mass_tracks_commands_under_gravity_and_drag():
    dyn = PointMassDynamics(PointMassConfig(), dt=0.1)
    p, v = torch.zeros(4, 3), torch.zeros(4, 3)
    direction = torch.nn.functional.normalize(torch.randn(4, 3), dim=-1)
    errors = []
    for t in range(60):
        cmd = (t + 1) * 0.1 * direction
        p, v = dyn.step(p, v, cmd, direction)
        errors.append((p - cmd).norm(dim=-1).max().item())
    assert max(errors[20:]) < 0.05
    # with no command change the UAV hovers: gravity is compensated
    hover = p.clone()
    for _ in range(30):
        p, v = dyn.step(p, v, hover, torch.zeros_like(hover))
    assert (p - hover).norm(dim=-1).max() < 1e-2


def test_point_mass_env_reaches_targets():
    env = UAVPathfindingEnv(num_envs=8, n_uavs=4, n_targets=2, dynamics="point_mass", seed=1, max_steps=400)
    td = env.reset()
    for _ in range(400):
        td = env.step(td.set(("agents", "action"), torch.full((8, 4, 3), 1.55)))["next"]
        assert torch.isfinite(td["agents", "position"]).all()
    assert td["agents", "info", "reached"].float().mean() > 0.9


# ----------------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(n_uavs=0), "n_uavs"),
        (dict(n_targets=7, n_uavs=6), "n_targets"),
        (dict(change_interval=0), "change_interval"),
        (dict(num_envs=0), "num_envs"),
        (dict(max_steps=0), "max_steps"),
        (dict(mode="central"), "mode"),
        (dict(dynamics="rigid"), "dynamics"),
        (dict(n_hazards=(4, 2)), r"n_hazards\[1\]"),
        (dict(planner_dropout=1.5), "planner_dropout"),
        (dict(planner_dropout=0.5, mode="ctfde"), "planner_dropout"),
    ],
)
def test_bad_constructor_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        UAVPathfindingEnv(**kwargs)


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(rho_u=-0.1), "rho_u"),
        (dict(rho_o=0.0), "rho_o"),
        (dict(h_min=3.0, h_max=2.0), "h_min"),
        (dict(d_com=float("nan")), "d_com"),
        (dict(d_nei=0.5), "d_nei"),
        (dict(dt=0), "dt"),
        (dict(world_low=(0, 0, 0), world_high=(0, 1, 1)), "world_low"),
        (dict(r_c=-1.0), "r_c"),
        (dict(ifds_margin=-0.01), r"ifds_margin must be in \[0, 0.5\)"),
        (dict(ifds_margin=0.5), r"ifds_margin must be in \[0, 0.5\)"),
    ],
)
def test_bad_scenario_values(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ScenarioConfig(**kwargs)


@pytest.mark.parametrize(
    "action,match",
    [
        (torch.full((2, 3, 3), float("nan")), r"inside \[0.1, 3.0\]"),
        (torch.full((2, 3, 3), 3.5), r"inside \[0.1, 3.0\]"),
        (torch.full((2, 3, 3), 0.0), r"inside \[0.1, 3.0\]"),
        (torch.full((2, 3, 2), 1.0), "shape"),
    ],
)
def test_bad_actions(action, match):
    env = UAVPathfindingEnv(num_envs=2, n_uavs=3, n_targets=1, seed=0)
    td = env.reset().set(("agents", "action"), action)
    with pytest.raises(ValueError, match=match):
        env.step(td)
