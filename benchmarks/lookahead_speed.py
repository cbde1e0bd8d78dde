"""Decision time of the lookahead (``LookaheadIFDSPolicy``): the fused kernel, the rollout it replaced, the env.

    python benchmarks/lookahead_speed.py [--envs 64] [--states 5] [--every 10] [--repeats 5] [--sizes 12 24]

Instances: env ``b`` of ``--envs`` flies seeded instance ``--seed + b`` (U6/V15: 6 UAVs, 4 target
areas, hazards redrawn every 15 steps, CTFDE), flown by the lookahead itself (``--horizon`` 10,
``gamma=1``, the 27 grid actions); decisions are timed at the states of steps ``0, --every, ...``
(``--states`` of them), so neighbours, hazards in reach and parked UAVs come as flying brings them.
One torch thread. Per state, in ``--repeats`` interleaved rounds (a burst of load from other
processes then spreads over all of them), each of:

* ``new``: ``policy.scores(td)``, the fused kernel
  (:func:`~torchrl_ctfde.planners.lookahead_kernels.lookahead_scores`);
* ``old``: :func:`_reference_scores`, the rollout the library used before (the env's
  ``obstacle_flow`` and ``path_reward`` over ``[*B, n, A, ...]`` candidate tensors), kept here;
* ``env``: the env stepping as many UAV-steps as one decision imagines (``envs x n x A x H``), in
  the lookahead's own batch layout: a ``UAVPathfindingEnv`` of ``envs x A`` envs (env ``b A + a``
  on instance ``--seed + b``, the same swarm size), reset before the block and stepped ``H`` times
  through ``env.step`` (the box mid-point action, each step's ``"next"`` the next input, hazard
  redraws included). ``ratio`` = decision time / env time (the target: at most 0.3);
* ``env serial``: the same UAV-steps as ``H x A`` calls of ``env.step`` on the ``--envs``-env batch
  (same instances, reset before the block): the env's per-call overhead then weighs ``A`` times
  more, so this ratio is the smaller one.

Medians over the rounds, summed over the states, are reported: labelled UAV-states per second
(``envs x n`` / decision time: one decision labels every UAV of every env, the distillation
learner's unit), the ratios to the env, the speed-up, and the decision time per UAV-state
(decision time / ``(envs x n)``); ``--sizes`` repeats it with 12 and 24 UAVs (``--big-states``
states). Every state also checks that new and old choose the same actions outside ties (old's
two best within ``2 (1e-3 + 1e-4 |best|)``). Writes ``benchmarks/results/lookahead_speed.json``.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import torch

from provenance import source_commit
from torchrl_ctfde.envs import UAVPathfindingEnv
from torchrl_ctfde.envs.planning import obstacle_flow
from torchrl_ctfde.envs.reward import path_reward
from torchrl_ctfde.evaluation import reset_instances
from torchrl_ctfde.planners import LookaheadIFDSPolicy

CHANGE_INTERVAL, N_TARGETS, MODE = 15, 4, "ctfde"
RTOL, ATOL = 1e-4, 1e-3


@torch.no_grad()
def _reference_scores(policy: LookaheadIFDSPolicy, td) -> torch.Tensor:
    """``[*B, n, A]`` scores as ``LookaheadIFDSPolicy.scores`` computed them before the fused kernel."""
    cfg = policy.scenario
    p = td.get(("agents", "position"))
    v = td.get(("agents", "velocity"))
    start, goal = td.get(("agents", "start")), td.get(("agents", "goal"))
    path = td.get(("agents", "info", "path_length"))[..., 0]
    arrived = td.get(("agents", "info", "reached"))[..., 0]
    hz, hz_mask = td.get(("hazards", "position")), td.get(("hazards", "mask"))[..., 0]
    hz_radius = td.get(("hazards", "radius"))[..., 0]
    n, A = p.shape[-2], policy.actions.shape[0]
    not_self = ~torch.eye(n, dtype=torch.bool, device=p.device)

    def per_action(x):  # [*B, n, ...] -> [*B, n, A, ...]
        return x.unsqueeze(p.dim() - 1).expand(*x.shape[: p.dim() - 1], A, *x.shape[p.dim() - 1:])

    q = per_action(p)
    start_a, goal_a, path_a, arrived_a = per_action(start), per_action(goal), per_action(path), per_action(arrived)
    action = policy.actions.to(p.device).expand(*q.shape[:-1], 3)
    uav_mask = not_self.unsqueeze(-2)
    hz_pos, hz_in = hz.unsqueeze(-3).unsqueeze(-3), hz_mask.unsqueeze(-2).unsqueeze(-2)
    hz_r = hz_radius.unsqueeze(-2).unsqueeze(-2)
    uav_v = v.unsqueeze(-3).unsqueeze(-3)
    hz_present = hz_in.expand(*q.shape[:-1], hz.shape[-2])
    local = policy.mode == "ctfde"
    score = torch.zeros(q.shape[:-1], device=p.device)
    discount = 1.0
    for h in range(policy.horizon):
        others = (p + v * (h * cfg.dt)).unsqueeze(-3).unsqueeze(-3)
        ubar, _ = obstacle_flow(cfg, q, goal_a, action, others, uav_v, uav_mask, hz_pos, hz_in,
                                local=local, hazard_radius=hz_r)
        ubar = torch.where(arrived_a.unsqueeze(-1), torch.zeros_like(ubar), ubar)
        new_q = q + ubar * cfg.dt
        segment = (new_q - q).norm(dim=-1)
        path_a = path_a + segment
        moved = (p + v * ((h + 1) * cfg.dt)).unsqueeze(-3).unsqueeze(-3)
        uav_dist = (new_q.unsqueeze(-2) - moved).norm(dim=-1)
        hz_dist = (new_q.unsqueeze(-2) - hz_pos).norm(dim=-1)
        reward, arrived_a, _ = path_reward(cfg, new_q, start_a, goal_a, hz_dist, hz_present, uav_dist,
                                           uav_mask.expand_as(uav_dist), segment, path_a, arrived_a)
        score = score + discount * reward
        discount *= policy.gamma
        q = new_q
    d = (q - goal_a).norm(dim=-1)
    d0 = (start_a - goal_a).norm(dim=-1).clamp(min=1e-6)
    terminal = -d.square() / (2 * d0 * cfg.v0 * cfg.dt)
    return score + discount * torch.where(arrived_a, torch.zeros_like(terminal), terminal)


def _timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def _env_block(env: UAVPathfindingEnv, seeds: list[int], steps: int) -> float:
    """Seconds of ``steps`` calls of ``env.step`` from the seeded instances (the reset untimed)."""
    td = reset_instances(env, seeds)
    action = torch.full((env.num_envs, env.n_uavs, 3), 1.55)
    t0 = time.perf_counter()
    for _ in range(steps):
        td.set(("agents", "action"), action)
        td = env.step(td)["next"]
    return time.perf_counter() - t0


def _same_choices(new: torch.Tensor, old: torch.Tensor) -> tuple[int, int]:
    """(UAV-states outside ties, those where new and old choose differently)."""
    top2 = old.topk(2, dim=-1).values
    untied = (top2[..., 0] - top2[..., 1]) > 2 * (ATOL + RTOL * top2[..., 0].abs())
    return int(untied.sum()), int((untied & (new.argmax(-1) != old.argmax(-1))).sum())


def bench_size(n_uavs: int, envs: int, seed: int, states: int, every: int, repeats: int, horizon: int) -> dict:
    seeds = list(range(seed, seed + envs))
    A = LookaheadIFDSPolicy().actions.shape[0]

    def make(num_envs, max_steps):  # a seeded instance's hazard redraws are tabled up to max_steps
        return UAVPathfindingEnv(num_envs=num_envs, n_uavs=n_uavs, n_targets=N_TARGETS,
                                 change_interval=CHANGE_INTERVAL, mode=MODE, max_steps=max_steps, seed=0)

    env, serial_env, wide = make(envs, every * states), make(envs, horizon * A), make(envs * A, horizon)
    policy = LookaheadIFDSPolicy(env.scenario, mode=MODE, horizon=horizon)
    td, snapshots = reset_instances(env, seeds), []
    for step in range(every * (states - 1) + 1):
        if step % every == 0:
            snapshots.append((step, td))
        if step < every * (states - 1):
            td = env.step(policy(td))["next"]
    # warm-up: every path once
    policy.scores(snapshots[0][1]), _reference_scores(policy, snapshots[0][1])
    _env_block(serial_env, seeds, 2), _env_block(wide, [s for s in seeds for _ in range(A)], 1)
    per_state = []
    for step, state in snapshots:
        times = {"new": [], "old": [], "env": [], "env_serial": []}
        for _ in range(repeats):
            times["new"].append(_timed(lambda: policy.scores(state)))
            times["old"].append(_timed(lambda: _reference_scores(policy, state)))
            times["env"].append(_env_block(wide, [s for s in seeds for _ in range(A)], horizon))
            times["env_serial"].append(_env_block(serial_env, seeds, horizon * A))
        new, old = policy.scores(state), _reference_scores(policy, state)
        untied, differ = _same_choices(new, old)
        per_state.append({
            "step": step, **{f"{k}_s": statistics.median(v) for k, v in times.items()},
            "parked": int(state["agents", "info", "reached"].sum()), "untied_states": untied,
            "different_choices": differ, "max_abs_score_diff": float((new - old).abs().max()),
        })
    total = {k: sum(s[f"{k}_s"] for s in per_state) for k in ("new", "old", "env", "env_serial")}
    labelled = envs * n_uavs * len(per_state)
    return {
        "n_uavs": n_uavs, "envs": envs, "candidates": A, "horizon": horizon, "states": len(per_state),
        "imagined_uav_steps_per_decision": envs * n_uavs * A * horizon,
        "decision_s": {"new": total["new"] / len(per_state), "old": total["old"] / len(per_state)},
        "env_s": total["env"] / len(per_state), "env_serial_s": total["env_serial"] / len(per_state),
        "uav_states_per_s": {"new": labelled / total["new"], "old": labelled / total["old"]},
        "us_per_uav_state": {"new": 1e6 * total["new"] / labelled, "old": 1e6 * total["old"] / labelled},
        "ratio_to_env": {"new": total["new"] / total["env"], "old": total["old"] / total["env"]},
        "ratio_to_env_serial": {"new": total["new"] / total["env_serial"], "old": total["old"] / total["env_serial"]},
        "speedup": total["old"] / total["new"],
        "different_choices": sum(s["different_choices"] for s in per_state),
        "untied_states": sum(s["untied_states"] for s in per_state),
        "per_state": per_state,
    }


def markdown(rows: list[dict]) -> str:
    lines = [
        "| swarm | decision new / old | labelled UAV-states/s new / old | speed-up | ratio to env new / old "
        "| (env serial) new / old | per UAV-state new / old | same choices |",
        "|---|---:|---:|---:|---:|---:|---:|---|",
    ]
    for r in rows:
        d, u, p = r["decision_s"], r["uav_states_per_s"], r["us_per_uav_state"]
        e, w = r["ratio_to_env"], r["ratio_to_env_serial"]
        lines.append(
            f"| U{r['n_uavs']} ({r['states']} states) | {1e3 * d['new']:.0f} / {1e3 * d['old']:.0f} ms "
            f"| {u['new']:,.0f} / {u['old']:,.0f} | {r['speedup']:.1f}x | {e['new']:.2f} / {e['old']:.2f} "
            f"| {w['new']:.2f} / {w['old']:.2f} | {p['new']:.0f} / {p['old']:.0f} us "
            f"| {r['untied_states'] - r['different_choices']}/{r['untied_states']} untied |"
        )
    return "\n".join(lines)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", type=int, default=64)
    parser.add_argument("--seed", type=int, default=50000)
    parser.add_argument("--states", type=int, default=5)
    parser.add_argument("--every", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--horizon", type=int, default=10)
    parser.add_argument("--sizes", type=int, nargs="*", default=[12, 24])
    parser.add_argument("--big-states", type=int, default=2)
    parser.add_argument("--big-repeats", type=int, default=3)
    parser.add_argument("--out", default=str(Path(__file__).parent / "results" / "lookahead_speed.json"))
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    load_before = os.getloadavg()
    rows = [bench_size(6, args.envs, args.seed, args.states, args.every, args.repeats, args.horizon)]
    for n in args.sizes:
        rows.append(bench_size(n, args.envs, args.seed, args.big_states, args.every, args.big_repeats, args.horizon))
    table = markdown(rows)
    print(table)
    result = dict(
        benchmark="lookahead_speed", command=" ".join(["python", *sys.argv]), commit=source_commit(),
        torch=torch.__version__, threads=torch.get_num_threads(), cpu=platform.machine(), cpu_count=os.cpu_count(),
        load_average_before=load_before, load_average_after=os.getloadavg(), mode=MODE,
        change_interval=CHANGE_INTERVAL, n_targets=N_TARGETS, seeds=[args.seed, args.seed + args.envs - 1],
        tie=f"2 * ({ATOL} + {RTOL} |best|)", sizes=rows, table=table,
    )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
