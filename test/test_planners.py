"""Tests of the non-learning planners, the position-command env and the table runner."""
import math
import sys

import pytest
import torch

from torchrl_ctfde.evaluation import reset_scene

from torchrl_ctfde.envs import ScenarioConfig, UAVPathfindingEnv
from torchrl_ctfde.evaluation import (
    InstanceSpec,
    PolicyMethod,
    evaluate,
    evaluate_instance,
    load_actor_checkpoint,
    CO_NOTE,
    markdown_table,
    summarize,
)
from torchrl_ctfde.planners import (
    ACOPlanner,
    FixedIFDSPolicy,
    InstanceState,
    ORCAPlanner,
    Planner,
    PlannerController,
    PositionCommandEnv,
    RRTStarPlanner,
)
from torchrl_ctfde.planners.base import segment_clearance

CFG = ScenarioConfig()


def _state(position, goal, hazards, active=None):
    position, goal = torch.tensor(position), torch.tensor(goal)
    hz = torch.tensor(hazards, dtype=torch.float32).reshape(-1, 3)
    act = torch.ones(position.shape[0], dtype=torch.bool) if active is None else torch.tensor(active)
    return InstanceState(position, torch.zeros_like(position), goal, hz, act, CFG)


def _planners():
    return [
        RRTStarPlanner(time_budget=0.1, seed=0),
        ACOPlanner(n_ants=16, n_iterations=6, seed=0),
        ORCAPlanner(),
    ]


# A wall of three hazards between start and goal: a path exists around it.
WALL = [[0.0, -1.0, 2.0], [0.0, 0.0, 2.0], [0.0, 1.0, 2.0]]
STARTS = [[-3.0, -0.5, 2.0], [-3.0, 0.5, 2.0]]
GOALS = [[3.0, -0.5, 2.0], [3.0, 0.5, 2.0]]


@pytest.mark.parametrize("planner", [RRTStarPlanner(time_budget=0.1, seed=0), ACOPlanner(n_ants=16, n_iterations=6, seed=0)],
                         ids=["rrt_star", "aco"])
def test_path_planners_return_collision_free_finite_paths(planner):
    state = _state(STARTS, GOALS, WALL)
    res = planner.plan(state)
    assert res.status == ["exact", "exact"]
    hz = torch.tensor(WALL)
    for i, path in enumerate(res.paths):
        assert torch.isfinite(path).all() and path.shape[0] >= 3  # it had to go around
        assert torch.allclose(path[0], state.position[i]) and torch.allclose(path[-1], state.goal[i], atol=1e-4)
        clear = segment_clearance(path[:-1], path[1:], hz)
        assert bool((clear > CFG.rho_ik).all()), clear.min()
        assert bool(((path[:, 2] >= CFG.h_min) & (path[:, 2] <= CFG.h_max)).all())
    assert res.time > 0


def _fly(planner, hazards, steps=150):
    env = PositionCommandEnv(num_envs=1, n_uavs=2, n_targets=1, change_interval=10_000, max_steps=steps, seed=0)
    td = reset_scene(env, start=torch.tensor(STARTS), goal=torch.tensor(GOALS), hazard_position=torch.tensor([hazards]))
    ctrl = PlannerController(planner, env.scenario)
    for _ in range(steps):
        td["agents", "position_command"] = ctrl(td)
        td = env.step(td)
        if td["next", "done"].all():
            break
        td = td["next"]
    return td["next"], ctrl


# ORCA is reactive: a wall square across the way is a local minimum for it (see the next test),
# so its closed-loop instance has one hazard on UAV 0's straight line instead.
@pytest.mark.parametrize(
    "planner,hazards",
    [(_planners()[0], WALL), (_planners()[1], WALL), (_planners()[2], [[0.0, -0.45, 2.0]])],
    ids=["rrt_star", "aco", "orca"],
)
def test_closed_loop_reaches_goals_without_collisions(planner, hazards):
    out, ctrl = _fly(planner, hazards)
    assert bool(out["terminated"].all()), out["agents", "info", "distance_to_goal"]
    assert int(out["agents", "info", "collisions"].sum()) == 0
    # static hazards: path planners plan at the start and when a UAV parks (here both arrive
    # together, or one after the other); ORCA reacts every step
    if planner.replan_every_step:
        assert ctrl.n_plans == ctrl._step
    else:
        assert 1 <= ctrl.n_plans <= 3
    assert ctrl.failures == []


def test_orca_stalls_in_front_of_a_wall_where_the_path_planners_get_through():
    out, ctrl = _fly(ORCAPlanner(), WALL, steps=120)
    assert not bool(out["terminated"].all())  # stuck at the wall's local minimum...
    assert int(out["agents", "info", "collisions"].sum()) == 0  # ...but safely
    assert float(out["agents", "position"][0, :, 0].max()) < 0.0


def test_start_inside_hazard_is_a_failure_record():
    state = _state([[0.0, 0.0, 2.0], [-3.0, 0.5, 2.0]], GOALS, [[0.1, 0.0, 2.0]])
    for planner in _planners():
        res = planner.plan(state)
        assert res.status[0] == "start_invalid", (planner.name, res.status)
        assert res.paths[0] is None and res.status[1] == "exact"
        assert res.failures == [(0, "start_invalid")]


def test_goal_inside_hazard_or_out_of_band_is_goal_invalid():
    state = _state(STARTS, [[3.0, -0.5, 2.0], [3.0, 0.5, 9.0]], [[3.1, -0.5, 2.0]])
    for planner in _planners():
        assert planner.plan(state).status == ["goal_invalid", "goal_invalid"], planner.name


def _cage(goal, step=1.0):
    g = torch.tensor(goal)
    offsets = [torch.tensor(d, dtype=torch.float32) * step for d in
               __import__("itertools").product((-1, 0, 1), repeat=3) if d != (0, 0, 0)]
    return torch.stack([g + o for o in offsets])


def test_enclosed_goal_is_unreachable():
    goal = [2.0, 0.0, 2.0]
    cage = _cage(goal)  # 26 hazards of collision radius 0.7 on a unit cube: no way in
    state = InstanceState(torch.tensor([[-3.0, 0.0, 2.0]]), torch.zeros(1, 3), torch.tensor([goal]), cage,
                          torch.ones(1, dtype=torch.bool), CFG)
    rrt = RRTStarPlanner(time_budget=0.1, seed=0).plan(state)
    assert rrt.status == ["approximate"] and rrt.failures == [(0, "approximate")]
    assert float((rrt.paths[0][-1] - state.goal[0]).norm()) > 0.5  # it ends outside the cage
    aco = ACOPlanner(n_ants=8, n_iterations=2, clearance=0.1, seed=0).plan(state)
    assert aco.status == ["no_path"] and aco.paths == [None]


def test_exhausted_time_budget_is_timeout():
    state = _state(STARTS, GOALS, WALL)
    aco = ACOPlanner(time_budget=1e-9, seed=0).plan(state)
    assert aco.status == ["timeout", "timeout"]
    rrt = RRTStarPlanner(time_budget=1e-6, seed=0).plan(state)
    assert set(rrt.status) <= {"timeout", "approximate"} and rrt.failures


class _Raises(Planner):
    name = "raises"

    def plan_uavs(self, state, uavs):
        raise RuntimeError("boom")


def test_planner_exception_is_an_error_status_and_a_table_row():
    res = _Raises().plan(_state(STARTS, GOALS, WALL))
    assert res.status == ["error", "error"] and "boom" in res.info["error"]
    rows = evaluate(_Raises(), [InstanceSpec(n_uavs=2, change_interval=5, seed=0, max_steps=12)], progress=False)
    assert rows[0]["error"] == "" and rows[0]["failed_plans"] >= 2 and "error" in rows[0]["failure_kinds"]

    def broken(td):
        raise ValueError("bad policy")

    row = evaluate_instance(broken, InstanceSpec(n_uavs=2, change_interval=5, seed=0, max_steps=5))
    assert "bad policy" in row["error"] and math.isnan(row["return_total"])
    assert summarize([row])[0]["errors"] == 1


def test_libraries_are_really_used():
    state = _state([[-3.0, 0.0, 2.0]], [[3.0, 0.0, 2.0]], [[0.0, 0.0, 2.0]])
    res = RRTStarPlanner(time_budget=0.05, seed=0).plan(state)
    assert "ompl" in sys.modules and res.info["iterations"] > 0
    import rvo23d  # noqa: F401

    orca = ORCAPlanner(time_horizon=5.0)
    state = _state([[-1.5, 0.0, 2.0]], [[3.0, 0.0, 2.0]], [[0.0, 0.02, 2.0]])
    step = orca.plan(state).paths[0][1] - state.position[0]
    assert "rvo23d" in sys.modules
    # the hazard straight ahead bends the velocity (a straight step would be (0.1, 0, 0))
    assert abs(float(step[1])) + abs(float(step[2])) > 1e-3 and float(step.norm()) <= 0.1 + 1e-5


def test_position_command_env_matches_the_ifds_env_step_for_step():
    kw = dict(num_envs=2, n_uavs=4, n_targets=2, change_interval=7, max_steps=40, seed=3)
    ref = UAVPathfindingEnv(**kw)
    env = PositionCommandEnv(max_speed=ref.scenario.u_max, **kw)
    td_r, td_p = ref.reset(), env.reset()
    assert torch.equal(td_r["agents", "position"], td_p["agents", "position"])
    assert torch.equal(td_r["hazards", "position"], td_p["hazards", "position"])
    policy = FixedIFDSPolicy((0.8, 2.0, 1.0))
    for _ in range(20):
        out_r = ref.step(policy(td_r))
        td_p["agents", "position_command"] = out_r["next", "agents", "position"]
        out_p = env.step(td_p)
        for key in [("agents", "position"), ("agents", "reward"), ("agents", "info", "collisions"),
                    ("agents", "observation"), ("hazards", "position"), ("hazards", "mask"), ("done",)]:
            assert torch.allclose(out_r["next", key].float(), out_p["next", key].float(), atol=1e-5), key
        td_r, td_p = out_r["next"], out_p["next"]


def test_position_command_env_bad_inputs():
    with pytest.raises(ValueError, match="max_speed"):
        PositionCommandEnv(num_envs=1, max_speed=0.0)
    with pytest.raises(ValueError, match="planner_dropout"):
        PositionCommandEnv(num_envs=1, planner_dropout=0.5)
    env = PositionCommandEnv(num_envs=1, n_uavs=2, n_targets=1, seed=0)
    td = env.reset()
    td["agents", "position_command"] = torch.full((1, 2, 3), float("nan"))
    with pytest.raises(ValueError, match="position_command"):
        env.step(td)


class _Straight(Planner):
    """Scripted: a straight line to the goal."""

    name = "straight"

    def plan_uavs(self, state, uavs):
        return [torch.stack([state.position[i], state.goal[i]]) for i in uavs], ["exact"] * len(uavs), {}


def test_runner_metrics_equal_hand_computation_on_scripted_two_uav_instance():
    start = [[-2.0, -0.5, 2.0], [-2.0, 0.5, 2.0]]
    goal = [[0.0, -0.05, 2.0], [0.0, 0.05, 2.0]]  # converging: they come within 2 rho_u = 0.4
    spec = InstanceSpec(n_uavs=2, n_targets=1, change_interval=10_000, seed=0, max_steps=50, n_hazards=(0, 1),
                        instance=dict(start=torch.tensor(start), goal=torch.tensor(goal)))
    row = evaluate_instance(_Straight(), spec, planner_kwargs=dict(yield_distance=0.0))
    # by hand: both fly straight at 0.1 per step, d0 = sqrt(2^2 + 0.45^2)
    d0 = math.hypot(2.0, 0.45)
    steps = next(t for t in range(1, 50) if d0 - 0.1 * t < CFG.d_com)
    rho, thr = CFG.rho_ij, CFG.d_thr
    per_uav, onsets, touching = 0.0, 0, False
    for t in range(1, steps + 1):
        y = 0.5 - 0.45 * (0.1 * t / d0)  # |y| of each UAV
        sep = 2 * y
        r = -(d0 - 0.1 * t) / d0 + (CFG.r_b if t == steps else 0.0)
        if sep < rho + thr:
            r += (sep - (rho + thr)) / rho - CFG.r_a
        r_in = getattr(CFG, "r_in", 0.0)  # the authors' in-contact term, where the env has it
        if r_in and sep < rho:
            r += (sep - rho) / rho - r_in
        per_uav += r
        if sep < rho and not touching:
            onsets += 1
        touching = sep < rho
    assert row["error"] == "" and row["success"] == 1.0 and row["steps"] == steps
    assert row["return"] == pytest.approx(per_uav, abs=1e-3)
    assert row["return_total"] == pytest.approx(2 * per_uav, abs=2e-3)
    assert row["collisions"] == onsets == 1  # one contact onset of one pair: Co. counts it once
    assert row["path_length"] == pytest.approx(0.1 * steps, abs=1e-4)
    assert row["n_plans"] == 1 and row["failed_plans"] == 0 and row["time"] > 0
    # with yielding on (the default), UAV 1 holds back and the contact never happens; its goal is
    # 0.1 from UAV 0's (the env's own goals are >= 0.9 apart), so it waits out the episode
    yielded = evaluate_instance(_Straight(), spec)
    assert yielded["collisions"] == 0 and yielded["reached_fraction"] == 0.5 and yielded["steps"] == 50


def test_replans_when_hazards_change():
    env = PositionCommandEnv(num_envs=1, n_uavs=2, n_targets=1, change_interval=5, max_steps=12, seed=1)
    td = env.reset()
    ctrl = PlannerController(_Straight(), env.scenario)
    for _ in range(12):
        td["agents", "position_command"] = ctrl(td)
        td = env.step(td)["next"]
    assert ctrl.n_plans == 3  # at steps 0, 5 and 10


def test_same_seed_same_instance_for_policies_and_planners(tmp_path):
    spec = InstanceSpec(n_uavs=3, change_interval=5, seed=7, max_steps=15)
    a = evaluate_instance(FixedIFDSPolicy(), spec, return_rollout=True)[1]
    b = evaluate_instance(ORCAPlanner(), spec, return_rollout=True)[1]
    assert torch.equal(a["agents", "start"][:, 0], b["agents", "start"][:, 0])
    assert torch.equal(a["hazards", "position"][:, 0], b["hazards", "position"][:, 0])


def test_load_policy_and_evaluate_a_learned_ctfde_actor(tmp_path):
    from torchrl_ctfde.envs.make import make_uav_env
    from torchrl_ctfde.modules.actor_critic import make_actor

    with pytest.raises(FileNotFoundError):
        load_actor_checkpoint(tmp_path / "missing.pt")
    torch.save({"weights": 1}, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="actor"):
        load_actor_checkpoint(tmp_path / "bad.pt")
    dim = make_uav_env(num_envs=1, n_uavs=3, n_targets=2, seed=0).observation_spec["agents", "observation"].shape[-1]
    actor = make_actor(dim, num_cells=(16,))
    torch.save({"actor": actor.state_dict(), "config": {"observation_dim": dim, "num_cells": [16], "mode": "ctfde",
                                                        "mean_field": True, "name": "CTFDE"}}, tmp_path / "ctfde.pt")
    method = load_actor_checkpoint(tmp_path / "ctfde.pt")
    assert isinstance(method, PolicyMethod) and method.name == "CTFDE" and method.spec.mean_field is not None
    row = evaluate_instance(method, InstanceSpec(n_uavs=3, n_targets=2, change_interval=5, seed=0, max_steps=10), raise_errors=True)
    assert row["error"] == "" and row["steps"] == 10 and row["time"] > 0
    md = markdown_table(summarize([row]))
    assert "| U3 | V5 | CTFDE |" in md
    assert md.endswith(CO_NOTE) and "pair contact counted once" in CO_NOTE  # the tables say what Co. counts


def test_bad_parameters_name_themselves():
    with pytest.raises(ValueError, match="time_budget"):
        RRTStarPlanner(time_budget=0)
    with pytest.raises(ValueError, match="goal_bias"):
        RRTStarPlanner(goal_bias=2.0)
    with pytest.raises(ValueError, match="n_ants"):
        ACOPlanner(n_ants=0)
    with pytest.raises(ValueError, match="evaporation"):
        ACOPlanner(evaporation=1.0)
    with pytest.raises(ValueError, match="time_horizon"):
        ORCAPlanner(time_horizon=-1)
    with pytest.raises(ValueError, match="retry_interval"):
        PlannerController(_Straight(), CFG, retry_interval=0)


# ----------------------------------------------------------------------------- tuned and lookahead IFDS
def test_tuned_ifds_grid_search_matches_serial_reference():
    """The batched grid search scores every point as flying each tuning seed alone would."""
    from torchrl_ctfde.evaluation import episode_summary
    from torchrl_ctfde.planners import TunedIFDSPolicy, action_grid

    seeds, kw = [20000, 20001], dict(n_uavs=3, n_targets=2, change_interval=5, max_steps=60, mode="ctfde")
    tuned = TunedIFDSPolicy.tune(seeds, points=2, collision_penalty=2.0, progress=False, **kw)
    grid = action_grid(2)
    assert tuned.scores["action"] == grid.tolist() and len(tuned.scores["score"]) == 8
    for g, action in enumerate(grid.tolist()):
        outs = [episode_summary(UAVPathfindingEnv(num_envs=1, seed=s, **kw), FixedIFDSPolicy(action)) for s in seeds]
        ret = sum(float(o["return"]) for o in outs) / len(seeds)
        co = sum(float(o["collisions"]) for o in outs) / len(seeds)
        assert tuned.scores["return"][g] == pytest.approx(ret, abs=1e-4)
        assert tuned.scores["score"][g] == pytest.approx(ret - 2.0 * co, abs=1e-4)
    best = max(range(8), key=lambda g: (tuned.scores["score"][g], -g))
    assert tuned.action.tolist() == pytest.approx(grid[best].tolist())
    assert tuned.mode == "ctfde" and TunedIFDSPolicy.from_dict(tuned.to_dict()).action.tolist() == tuned.action.tolist()


def test_load_or_tune_reuses_only_a_file_tuned_for_the_same_instances_and_planner(tmp_path, monkeypatch):
    from torchrl_ctfde.envs import ScenarioConfig
    from torchrl_ctfde.planners import TunedIFDSPolicy

    real, calls = TunedIFDSPolicy.tune.__func__, []

    def counting(cls, seeds, **kw):
        calls.append(kw["scenario"].ifds_margin)
        return real(cls, seeds, **kw)

    monkeypatch.setattr(TunedIFDSPolicy, "tune", classmethod(counting))
    path = tmp_path / "cell.json"
    kw = dict(n_uavs=3, n_targets=2, change_interval=5, max_steps=40, points=2, progress=False)
    margin = ScenarioConfig(ifds_margin=0.1)
    first = TunedIFDSPolicy.load_or_tune(path, [20000, 20001], scenario=margin, **kw)
    assert calls == [0.1] and first.scores["ifds_margin"] == 0.1 and first.scores["max_steps"] == 40
    again = TunedIFDSPolicy.load_or_tune(path, [20000, 20001], scenario=margin, **kw)
    assert calls == [0.1] and again.action.tolist() == first.action.tolist()  # read, not tuned
    # another margin, other seeds, another horizon or swarm: tuned again (and the file replaced)
    TunedIFDSPolicy.load_or_tune(path, [20000, 20001], scenario=ScenarioConfig(), **kw)
    TunedIFDSPolicy.load_or_tune(path, [20000, 20002], **kw)
    TunedIFDSPolicy.load_or_tune(path, [20000, 20002], **{**kw, "max_steps": 30})
    TunedIFDSPolicy.load_or_tune(path, [20000, 20002], **{**kw, "max_steps": 30, "n_uavs": 2})
    assert calls == [0.1, 0.0, 0.0, 0.0, 0.0]
    assert TunedIFDSPolicy.load(path).scores["n_uavs"] == 2


def test_action_grid_includes_the_corners():
    from torchrl_ctfde.planners import action_grid

    g = action_grid(5)
    assert g.shape == (125, 3)
    assert g.min().item() == pytest.approx(0.1) and g.max().item() == pytest.approx(3.0)
    assert [0.1, 0.1, 0.1] in [[round(x, 4) for x in a] for a in g.tolist()]
    with pytest.raises(ValueError, match="points"):
        action_grid(0)


def _lookahead_reference(cfg, td, actions, horizon, local, gamma=1.0, neighbours=True):
    """Per UAV and action, Python loops: fly the UAV alone among predicted neighbours and hazards.

    ``gamma`` discounts the imagined rewards and the terminal cost; ``neighbours=False`` leaves the
    other UAVs out of the imagined flow (they still count in the reward).
    """
    from torchrl_ctfde.envs import ifds_velocity
    from torchrl_ctfde.envs.reward import path_reward

    p, v = td["agents", "position"][0].double(), td["agents", "velocity"][0].double()
    start, goal = td["agents", "start"][0].double(), td["agents", "goal"][0].double()
    path0 = td["agents", "info", "path_length"][0, :, 0].double()
    reached0 = td["agents", "info", "reached"][0, :, 0]
    hz, hm = td["hazards", "position"][0].double(), td["hazards", "mask"][0, :, 0]
    n = p.shape[0]
    out = torch.zeros(n, len(actions), dtype=torch.float64)
    for i in range(n):
        for a, action in enumerate(actions):
            q, path, arrived, total = p[i].clone(), path0[i].clone(), bool(reached0[i]), 0.0
            for h in range(horizon):
                others = p + v * (h * cfg.dt)
                centres, radii, vels = [], [], []
                for j in range(n):
                    if neighbours and j != i and (not local or (q - others[j]).norm() < cfg.d_nei):
                        centres.append(others[j]), radii.append(cfg.rho_ij), vels.append(v[j])
                for k in range(hz.shape[0]):
                    if hm[k] and (q - hz[k]).norm() < cfg.d_nei:
                        centres.append(hz[k]), radii.append(cfg.rho_ik), vels.append(torch.zeros(3, dtype=torch.float64))
                if centres:
                    ubar = ifds_velocity(q[None], goal[i][None], torch.tensor([action], dtype=torch.float64),
                                         torch.stack(centres)[None], torch.tensor([radii], dtype=torch.float64),
                                         torch.ones(1, len(centres), dtype=torch.bool), torch.stack(vels)[None],
                                         v0=cfg.v0, arrival_radius=cfg.v0 * cfg.dt, u_max=cfg.u_max,
                                         surface_floor=cfg.surface_floor, tangent_frame=cfg.tangent_frame)[0]
                else:
                    d = (goal[i] - q).norm()
                    ubar = (goal[i] - q) * cfg.v0 / max(float(d), cfg.v0 * cfg.dt)
                if arrived:
                    ubar = torch.zeros(3, dtype=torch.float64)
                new_q = q + ubar * cfg.dt
                seg = (new_q - q).norm()
                path = path + seg
                moved = p + v * ((h + 1) * cfg.dt)
                r, reached, _ = path_reward(
                    cfg, new_q[None], start[i][None], goal[i][None], (new_q - hz).norm(dim=-1)[None], hm[None],
                    (new_q - moved).norm(dim=-1)[None], (torch.arange(n) != i)[None], seg[None], path[None],
                    torch.tensor([arrived]))
                total += gamma ** h * float(r)
                arrived, q = bool(reached), new_q
            if not arrived:
                d0 = float((start[i] - goal[i]).norm())
                total -= gamma ** horizon * float((q - goal[i]).norm()) ** 2 / (2 * d0 * cfg.v0 * cfg.dt)
            out[i, a] = total
    return out


@pytest.mark.parametrize("mode, n_uavs, gamma", [
    ("ctfde", 3, 1.0), ("ctpde", 3, 1.0),
    ("ctfde", 4, 1.0),  # UAVs within d_nei of each other: the local flow's neighbours matter
    ("ctfde", 4, 0.6),
])
def test_lookahead_scores_match_bruteforce_reference(mode, n_uavs, gamma):
    from torchrl_ctfde.planners import FixedIFDSPolicy, LookaheadIFDSPolicy

    env = UAVPathfindingEnv(num_envs=1, n_uavs=n_uavs, n_targets=2, change_interval=15, mode=mode, seed=5)
    td = env.reset()
    for _ in range(25):  # fly a little so velocities, path lengths and neighbours are not trivial
        td = env.step(FixedIFDSPolicy()(td))["next"]
    planner = LookaheadIFDSPolicy(env.scenario, mode=mode, horizon=3, gamma=gamma)
    got = planner.scores(td)[0].double()
    actions, local = planner.actions.tolist(), mode == "ctfde"
    ref = _lookahead_reference(env.scenario, td, actions, 3, local=local, gamma=gamma)
    torch.testing.assert_close(got, ref, rtol=1e-4, atol=1e-3)
    # the scene must tell a planner that gets the discount or the neighbours wrong from a right one
    if gamma != 1.0:
        undiscounted = _lookahead_reference(env.scenario, td, actions, 3, local=local)
        assert (ref - undiscounted).abs().max() > 1.0
    if n_uavs == 4:
        p = td["agents", "position"][0]
        assert ((torch.cdist(p, p) + 1e3 * torch.eye(n_uavs)) < env.scenario.d_nei).any()
        alone = _lookahead_reference(env.scenario, td, actions, 3, local=local, gamma=gamma, neighbours=False)
        assert (ref - alone).abs().max() > 0.1 and (ref.argmax(-1) != alone.argmax(-1)).any()
    action = planner(td.clone())["agents", "action"][0]
    torch.testing.assert_close(action, planner.actions[ref.argmax(-1)].float())


def test_lookahead_beats_the_fixed_planner_on_held_out_instances():
    from torchrl_ctfde.evaluation import episode_summary, reset_instances
    from torchrl_ctfde.planners import FixedIFDSPolicy, LookaheadIFDSPolicy

    env = UAVPathfindingEnv(num_envs=4, n_uavs=4, n_targets=2, change_interval=15, mode="ctfde", max_steps=200, seed=0)
    seeds = [30000, 30001, 30002, 30003]
    fixed = episode_summary(env, FixedIFDSPolicy(), tensordict=reset_instances(env, seeds))
    look = episode_summary(env, LookaheadIFDSPolicy(env.scenario, horizon=6), tensordict=reset_instances(env, seeds))
    assert float(look["return"].mean()) > float(fixed["return"].mean())
    assert float(look["collisions"].sum()) <= float(fixed["collisions"].sum())


@pytest.mark.parametrize("kwargs, match", [
    (dict(mode="central"), "mode"), (dict(horizon=0), "horizon"), (dict(gamma=0.0), "gamma"),
    (dict(actions=[[0.0, 1.0, 1.0]]), r"actions must lie"), (dict(actions=[1.0, 1.0, 1.0]), "shape"),
])
def test_lookahead_bad_arguments(kwargs, match):
    from torchrl_ctfde.planners import LookaheadIFDSPolicy

    with pytest.raises(ValueError, match=match):
        LookaheadIFDSPolicy(**kwargs)
