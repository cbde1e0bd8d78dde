"""The lookahead's separation barrier (``LookaheadIFDSPolicy(safety_margin=...)``).

The fused kernel's separations against the env-flow reference, the barrier's choice rule, a seeded
crowded scene that the unfiltered lookahead flies into contact and the filtered one does not,
degenerate geometry, and the options' validation.
"""
import math

import pytest
import torch

from torchrl_ctfde.envs import ScenarioConfig, UAVPathfindingEnv
from torchrl_ctfde.evaluation import episode_summary, reset_instances, reset_scene
from torchrl_ctfde.planners import LookaheadIFDSPolicy
from torchrl_ctfde.planners.lookahead_kernels import barrier_choice, barrier_slack, rollout_scores
from torchrl_ctfde.planners.tuned_ifds import action_grid

RTOL, ATOL = 1e-4, 1e-3


def _slack(clearance, policy):
    """The barrier's worst-step slack of every candidate (``barrier_choice``'s rule, written out)."""
    b = torch.minimum(clearance[..., 0] - policy.safety_margin, clearance[..., 1])
    floor = torch.stack([(1 - policy.safety_rate) ** h * b[..., 0].clamp(max=0) for h in range(1, b.shape[-1])], -1)
    return (b[..., 1:] - floor).amin(-1)


def _assert_same_safe_choices(policy, td):
    """Fused clearances and scores close to the reference's; the same choices outside ties."""
    ref_score, ref_sep = rollout_scores(policy, td, separation=True)
    score, sep = policy.scores(td, separation=True)
    torch.testing.assert_close(score, ref_score, rtol=RTOL, atol=ATOL)
    torch.testing.assert_close(sep, ref_sep, rtol=0, atol=1e-4)
    got, ref = policy.choose(score, sep), policy.choose(ref_score, ref_sep)
    choice = policy(td.clone()).get(("agents", "action"))
    assert torch.equal(choice, policy.actions[got])
    # a reference tie: the chosen candidate's slack within 1e-4 of the barrier or of the best
    # slack, or its score within twice the score tolerance of the reference's choice
    slack = _slack(ref_sep, policy)
    pick = lambda x, c: x.gather(-1, c.unsqueeze(-1))[..., 0]  # noqa: E731
    tie = 2 * (ATOL + RTOL * pick(ref_score, ref).abs())
    tied = ((pick(slack, got).abs() < 1e-4) | (pick(slack, ref).abs() < 1e-4)
            | ((pick(slack, got) - slack.amax(-1)).abs() < 1e-4)
            | ((pick(ref_score, got) - pick(ref_score, ref)).abs() <= tie))
    assert bool(((got == ref) | tied).all()), f"{int(((got != ref) & ~tied).sum())} choices differ outside a tie"
    return int((slack < 0).all(-1).sum()), int((got != score.argmax(-1)).sum())


@pytest.mark.parametrize("mode, n_uavs, seed0", [("ctfde", 8, 100), ("ctpde", 6, 200)])
def test_fused_separation_and_choice_match_the_reference(one_thread, mode, n_uavs, seed0):
    env = UAVPathfindingEnv(num_envs=4, n_uavs=n_uavs, n_targets=2, change_interval=15, mode=mode, max_steps=80, seed=0)
    policy = LookaheadIFDSPolicy(env.scenario, mode=mode, horizon=5, safety_margin=0.3, safety_rate=0.5)
    td = reset_instances(env, list(range(seed0, seed0 + 4)))
    unsafe = filtered = 0
    for step in range(80):
        if step % 8 == 0:
            u, f = _assert_same_safe_choices(policy, td)
            unsafe, filtered = unsafe + u, filtered + f
        td = env.step(policy(td))["next"]
        if bool(td["done"].all()):
            break
    assert filtered > 0  # the barrier changed some choices in the compared states


def test_barrier_choice_rule():
    score = torch.tensor([[5.0, 4.0, 3.0, 2.0]])
    free = lambda moving: torch.stack([moving, torch.ones_like(moving)], -1)  # noqa: E731  (no static obstacle)
    # one UAV, four candidates, now and two imagined steps, clearance to the nearest moving UAV; margin 0.1
    moving = torch.tensor([[[0.2, 0.05, 0.4], [0.2, 0.15, 0.12], [0.2, 0.3, 0.5], [0.2, 0.5, 0.55]]])
    assert barrier_choice(score, free(moving), 0.1, 1.0).tolist() == [1]  # the best safe one
    # margin 0.4: only candidate 3 is safe; capped, none is: the least violation, the best score among equals
    assert barrier_choice(score, free(moving), 0.4, 1.0).tolist() == [3]
    assert barrier_choice(score, free(moving.clamp(max=0.3)), 0.4, 1.0).tolist() == [2]
    # a static obstacle (parked UAV or hazard) counts without the margin
    static = torch.stack([moving.clamp(min=1.0), moving], -1)
    assert barrier_choice(score, static, 0.4, 1.0).tolist() == [0]
    assert barrier_choice(score, torch.stack([moving, moving.clamp(max=0.1)], -1), 0.1, 1.0).tolist() == [1]
    # inside the margin now (b_0 = -0.2): rate 1 asks b_h >= 0, rate 0.5 lets b_h rise from -0.1
    inside = torch.tensor([[[-0.1, 0.02, 0.06], [-0.1, 0.1, 0.2]]])
    assert barrier_choice(score[:, :2], free(inside), 0.1, 1.0).tolist() == [1]
    assert barrier_choice(score[:, :2], free(inside), 0.1, 0.5).tolist() == [0]


def _swap_scene(n_uavs: int, seed: int):
    """UAVs on a circle of radius 3 flying to the antipodal points: the swarm meets in the middle."""
    g = torch.Generator().manual_seed(seed)
    angle = torch.arange(n_uavs) * 2 * math.pi / n_uavs + 0.2 * torch.rand(n_uavs, generator=g)
    ring = torch.stack([3.0 * angle.cos(), 3.0 * angle.sin(), torch.zeros(n_uavs)], -1)
    lift = torch.tensor([0.0, 0.0, 3.0])
    return ring + lift, -ring + lift + 0.05 * torch.randn(n_uavs, 3, generator=g)


def test_barrier_keeps_a_crowded_swap_free_of_contacts(one_thread):
    env = UAVPathfindingEnv(num_envs=1, n_uavs=8, n_targets=1, change_interval=1000, mode="ctfde", max_steps=150, seed=0)
    start, goal = _swap_scene(8, seed=0)
    out = {}
    for margin in (None, 0.1):
        policy = LookaheadIFDSPolicy(env.scenario, safety_margin=margin, safety_rate=0.5)
        out[margin] = episode_summary(env, policy, tensordict=reset_scene(env, start=start, goal=goal))
    assert float(out[None]["collisions"]) >= 1  # unfiltered: the swarm grazes in the middle
    assert float(out[0.1]["collisions"]) == 0 and bool(out[0.1]["success"].all())
    assert float(out[0.1]["return"]) > float(out[None]["return"]) - 10.0


def test_barrier_on_degenerate_geometry(one_thread):
    """Coincident UAVs, zero velocities, a UAV parked, a lone UAV: finite separations and a grid action."""
    env = UAVPathfindingEnv(num_envs=3, n_uavs=3, n_targets=2, change_interval=15, mode="ctfde", seed=3)
    td = env.reset()
    pos = td["agents", "position"].clone()
    pos[0, 1] = pos[0, 0]  # coincident
    pos[1, 2] = pos[1, 0] + torch.tensor([0.3, 0.0, 0.0])  # already inside the contact distance
    td["agents", "position"], td["agents", "velocity"] = pos, torch.zeros_like(pos)
    reached = td["agents", "info", "reached"].clone()
    reached[2, 0] = True
    td["agents", "info", "reached"] = reached
    for rate in (1.0, 0.5):
        policy = LookaheadIFDSPolicy(env.scenario, horizon=4, safety_margin=0.2, safety_rate=rate)
        score, sep = policy.scores(td, separation=True)
        assert torch.isfinite(score).all() and torch.isfinite(sep).all()
        cfg = env.scenario
        cap = cfg.d_nei - max(cfg.rho_ij, cfg.rho_ik)
        assert float(sep[0, 0, :, 0, 0].max()) == pytest.approx(-cfg.rho_ij) and float(sep[2, 0].min()) == pytest.approx(cap)
        _assert_same_safe_choices(policy, td)
        action = policy(td.clone())["agents", "action"]
        assert ((action.unsqueeze(-2) == policy.actions).all(-1).any(-1)).all()
    lone = UAVPathfindingEnv(num_envs=1, n_uavs=1, n_targets=1, mode="ctfde", seed=4)
    _, sep = LookaheadIFDSPolicy(lone.scenario, horizon=3, safety_margin=0.1).scores(lone.reset(), separation=True)
    assert bool((sep[..., 0] == lone.scenario.d_nei - max(lone.scenario.rho_ij, lone.scenario.rho_ik)).all())


def test_slack_matches_the_written_out_rule():
    g = torch.Generator().manual_seed(5)
    clearance = torch.rand(2, 3, 4, 6, 2, generator=g) - 0.3
    policy = LookaheadIFDSPolicy(safety_margin=0.2, safety_rate=0.5)
    torch.testing.assert_close(barrier_slack(clearance, 0.2, 0.5), _slack(clearance, policy))


def test_active_rollouts_score_the_active_uavs_as_the_full_ones(one_thread):
    env = UAVPathfindingEnv(num_envs=3, n_uavs=8, n_targets=2, change_interval=15, mode="ctfde", seed=0)
    td = reset_instances(env, [300, 301, 302])
    policy = LookaheadIFDSPolicy(env.scenario, horizon=5, safety_margin=0.1)
    active = torch.rand(3, 8, generator=torch.Generator().manual_seed(1)) < 0.4
    full = policy.scores(td, separation=True)
    some = policy.scores(td, separation=True, active=active)
    for a, b in zip(some, full):
        torch.testing.assert_close(a[active], b[active], rtol=0, atol=0)


def test_refined_lookahead_searches_the_fine_grid_where_the_coarse_one_has_no_safe_action(one_thread):
    env = UAVPathfindingEnv(num_envs=1, n_uavs=12, n_targets=1, change_interval=1000, mode="ctfde", max_steps=100, seed=0)
    start, goal = _swap_scene(12, seed=1)
    coarse, fine = action_grid(3), action_grid(5)
    policy = LookaheadIFDSPolicy(env.scenario, horizon=5, safety_margin=0.3, safety_rate=0.5, refine_actions=fine)
    every = LookaheadIFDSPolicy(env.scenario, horizon=5, actions=torch.cat([coarse, fine]), safety_margin=0.3,
                                safety_rate=0.5)
    td, stuck_states, refined = reset_scene(env, start=start, goal=goal), 0, 0
    for _ in range(60):
        # brute force: every candidate of both grids rolled out for every UAV; a UAV with a safe coarse
        # candidate flies the coarse grid's barrier choice, any other the choice among both grids
        score, clearance = every.scores(td, separation=True)
        first = barrier_choice(score[..., :27], clearance[..., :27, :, :], 0.3, 0.5)
        both = barrier_choice(score, clearance, 0.3, 0.5)
        stuck = ~(barrier_slack(clearance[..., :27, :, :], 0.3, 0.5) >= 0).any(-1)
        expected = every.actions[torch.where(stuck, both, first)]
        action = policy(td.clone()).get(("agents", "action"))
        assert torch.equal(action, expected)
        stuck_states += int(stuck.sum())
        refined += int((stuck & (every.actions[both] != every.actions[first]).any(-1)).sum())
        td = env.step(td.set(("agents", "action"), action))["next"]
        if bool(td["done"].all()):
            break
    # the scene leaves the coarse grid without a safe action somewhere, and the fine grid changes some choices
    assert stuck_states > 0 and refined > 0
    assert "refine_actions=125" in repr(policy)


@pytest.mark.parametrize("kwargs, match", [
    (dict(safety_margin=-0.1), r"safety_margin must be in \[0, 1.3\]"),
    (dict(safety_margin=1.4), r"safety_margin must be in \[0, 1.3\]"),
    (dict(safety_margin=True), "safety_margin"),
    (dict(safety_margin=0.1, safety_rate=0.0), r"safety_rate must be in \(0, 1\]"),
    (dict(safety_rate=1.5), r"safety_rate must be in \(0, 1\]"),
    (dict(scenario=ScenarioConfig(d_nei=3.0), safety_margin=2.4), r"safety_margin must be in \[0, 2.3\]"),
    (dict(refine_actions=action_grid(5)), "refine_actions needs safety_margin"),
    (dict(safety_margin=0.1, refine_actions=[[0.0, 1.0, 1.0]]), r"refine_actions must lie in \[0.1, 3.0\]\^3"),
    (dict(safety_margin=0.1, refine_actions=[1.0, 1.0, 1.0]), r"refine_actions must have shape \[A, 3\]"),
])
def test_safety_options_are_validated(kwargs, match):
    with pytest.raises(ValueError, match=match):
        LookaheadIFDSPolicy(**kwargs)
