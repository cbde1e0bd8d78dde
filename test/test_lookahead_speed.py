"""The fused lookahead (``planners/lookahead_kernels.py``) against the implementation it replaced.

:func:`~torchrl_ctfde.planners.lookahead_kernels.rollout_scores` is the lookahead as it was before
the fused kernel: every imagined step calls the env's own
:func:`~torchrl_ctfde.envs.planning.obstacle_flow` and :func:`~torchrl_ctfde.envs.reward.path_reward`
on ``[*B, n, A, ...]`` candidate tensors (the brute-force per-UAV reference of ``test_planners.py``
checks the planner independently). Both fly the
same seeded instances; the scores must agree to ``rtol=1e-4, atol=1e-3`` and the chosen actions
must be the same, except where the reference's two best candidates tie: a UAV-state ties when
its best and second-best reference scores are within ``TIE = 2 * (1e-3 + 1e-4 |best|)`` (twice
the score tolerance: scores that close can swap order under float rounding alone), and then the
new choice must still score within ``TIE`` of the reference's best. (A candidate whose imagined
distance lands within float rounding of a threshold can differ by that term's jump, see
``planners/lookahead_kernels.py``; the seeded instances here have none.)
"""
import pytest
import torch

from torchrl_ctfde.envs import ScenarioConfig, UAVPathfindingEnv
from torchrl_ctfde.evaluation import reset_instances
from torchrl_ctfde.planners import LookaheadIFDSPolicy
from torchrl_ctfde.planners.lookahead_kernels import rollout_scores

RTOL, ATOL = 1e-4, 1e-3


def _assert_same_choices(policy: LookaheadIFDSPolicy, td) -> dict:
    """Scores close, actions equal outside ties (module docstring); returns what the state held."""
    ref, got = rollout_scores(policy, td), policy.scores(td)
    torch.testing.assert_close(got, ref, rtol=RTOL, atol=ATOL)
    top2 = ref.topk(2, dim=-1).values
    tie = 2 * (ATOL + RTOL * top2[..., 0].abs())
    tied = (top2[..., 0] - top2[..., 1]) <= tie
    choice = policy(td.clone()).get(("agents", "action"))
    same = (choice == policy.actions[ref.argmax(-1)]).all(-1)
    assert bool((same | tied).all()), f"{int((~same & ~tied).sum())} UAV-states chose differently outside a tie"
    chosen = got.argmax(-1, keepdim=True)
    assert bool((top2[..., 0] - ref.gather(-1, chosen)[..., 0] <= tie).all())
    cfg = policy.scenario
    hz_dist = (td["agents", "position"].unsqueeze(-2) - td["hazards", "position"].unsqueeze(-3)).norm(dim=-1)
    return {
        "states": tied.numel(), "untied": int((~tied).sum()),
        "parked": int(td["agents", "info", "reached"].sum()),
        "hazard_in_reach": int(((hz_dist < cfg.d_nei) & td["hazards", "mask"][..., 0].unsqueeze(-2)).sum()),
        "hazard_threat": int(((hz_dist < cfg.rho_ik + cfg.d_thr) & td["hazards", "mask"][..., 0].unsqueeze(-2)).sum()),
    }


@pytest.mark.parametrize("mode, n_uavs, horizon, gamma, scenario, seed0", [
    ("ctfde", 6, 10, 1.0, {}, 100),
    ("ctpde", 6, 10, 1.0, {}, 200),
    ("ctfde", 6, 4, 0.9, {}, 300),  # a non-default horizon and discount
    ("ctpde", 5, 7, 0.8, {"tangent_frame": "world"}, 400),
    ("ctfde", 8, 6, 0.95, {"ifds_margin": 0.15}, 500),
])
def test_fused_lookahead_flies_as_the_reference(one_thread, mode, n_uavs, horizon, gamma, scenario, seed0):
    env = UAVPathfindingEnv(num_envs=6, n_uavs=n_uavs, n_targets=4, change_interval=15, mode=mode, max_steps=140,
                            scenario=ScenarioConfig(**scenario), seed=0)
    policy = LookaheadIFDSPolicy(env.scenario, mode=mode, horizon=horizon, gamma=gamma)
    td = reset_instances(env, list(range(seed0, seed0 + 6)))
    seen = []
    for step in range(140):
        if step % 12 == 0:
            seen.append(_assert_same_choices(policy, td))
        td = env.step(policy(td))["next"]
        if bool(td["done"].all()):
            break
    # the compared states held what the kernel treats apart: parked UAVs, hazards within d_nei
    # and inside a threat zone, and UAV-states with a clear best candidate
    total = {k: sum(s[k] for s in seen) for k in seen[0]}
    assert total["parked"] > 0 and total["hazard_in_reach"] > 0 and total["hazard_threat"] > 0
    assert total["untied"] > total["states"] // 2


def test_fused_lookahead_degenerate_scenes(one_thread):
    """A UAV straight above a hazard (the tangent frame's pole), two coincident UAVs, a UAV on its
    goal, a lone UAV in a swarm of one, no hazard at all, and leading batch dimensions."""
    env = UAVPathfindingEnv(num_envs=4, n_uavs=3, n_targets=2, change_interval=15, mode="ctfde", seed=3)
    td = env.reset()
    pos, hz = td["agents", "position"].clone(), td["hazards", "position"].clone()
    pos[0, 0] = hz[0, 0] + torch.tensor([0.0, 0.0, 0.9])  # pole of hazard 0, within d_nei
    pos[1, 1] = pos[1, 0]  # coincident UAVs
    goal = td["agents", "goal"].clone()
    goal[2, 2] = pos[2, 2]  # on its goal
    td["agents", "position"], td["agents", "goal"] = pos, goal
    td["agents", "velocity"] = 0.3 * torch.randn(4, 3, 3, generator=torch.Generator().manual_seed(0))
    mask = td["hazards", "mask"].clone()
    mask[3] = False  # no hazard in env 3
    td["hazards", "mask"] = mask
    for mode in ("ctfde", "ctpde"):
        policy = LookaheadIFDSPolicy(env.scenario, mode=mode, horizon=5)
        _assert_same_choices(policy, td)
        grid = td.reshape(2, 2)
        torch.testing.assert_close(policy.scores(grid), policy.scores(td).reshape(2, 2, 3, -1))
    lone = UAVPathfindingEnv(num_envs=2, n_uavs=1, n_targets=1, mode="ctfde", seed=4)
    _assert_same_choices(LookaheadIFDSPolicy(lone.scenario, horizon=5), lone.reset())


def test_padded_hazard_slots_leave_the_dense_rollouts_unchanged(one_thread):
    # what LookaheadIFDSPolicy(compile=True) rolls out: the same scores and clearances with the
    # hazard slots padded by empty ones (a radius of 1, at the origin), for 2 and 0 hazard slots
    from torchrl_ctfde.planners.lookahead_ifds import HAZARD_SLOT_BLOCK, _pad_hazard_slots

    for n_targets in (2, 0):
        env = UAVPathfindingEnv(num_envs=3, n_uavs=4, n_targets=max(n_targets, 1), mode="ctfde", seed=6)
        td = env.reset()
        if not n_targets:
            td = td.select("agents").set("hazards", td["hazards"][:, :0])
        policy = LookaheadIFDSPolicy(env.scenario, horizon=4)
        padded = _pad_hazard_slots(td)
        assert padded["hazards", "position"].shape[-2] == HAZARD_SLOT_BLOCK
        assert int(padded["hazards", "mask"].sum()) == int(td["hazards", "mask"].sum())
        ref, got = rollout_scores(policy, td, separation=True), rollout_scores(policy, padded, separation=True)
        for a, b in zip(ref, got):
            torch.testing.assert_close(b, a, rtol=0, atol=1e-5)


def test_bad_compile_option_is_refused():
    with pytest.raises(ValueError, match="compile must be True or False, got 'yes'"):
        LookaheadIFDSPolicy(compile="yes")
