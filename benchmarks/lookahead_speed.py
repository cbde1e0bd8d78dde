"""Decision time of the lookahead (``LookaheadIFDSPolicy``): the fused kernel, the rollout it replaced, the env.

    python benchmarks/lookahead_speed.py [--envs 64] [--states 5] [--every 10] [--repeats 5] [--sizes 12 24]

Env ``b`` of ``--envs`` flies seeded U6/V15 instance ``--seed + b`` (CTFDE) with the lookahead
itself (``--horizon`` 10, ``gamma=1``, the 27 grid actions); decisions are timed at steps
``0, --every, ...`` (``--states`` of them), one torch thread, in ``--repeats`` interleaved rounds:

* ``new``: ``policy.scores(td)``, the fused kernel (``planners/lookahead_kernels.py``);
* ``old``: :func:`~torchrl_ctfde.planners.lookahead_kernels.rollout_scores`, the rollout it replaced (``obstacle_flow`` and
  ``path_reward`` over ``[*B, n, A, ...]`` candidate tensors);
* ``env``: the env stepping the UAV-steps one decision imagines (``envs x n x A x H``) in the
  lookahead's batch layout: ``H`` steps of an ``envs x A``-env batch of the same instances (the
  box mid-point action, reset untimed); ``ratio`` = decision time / env time (target: at most 0.3);
* ``env serial``: the same UAV-steps as ``H x A`` steps of the ``--envs``-env batch.

Medians over the rounds, summed over the states: labelled UAV-states per second (``envs x n`` per
decision), the ratios to the env, the speed-up, the time per UAV-state; ``--sizes`` repeats it
with 12 and 24 UAVs (``--big-states`` states). Each state also checks that new and old choose the
same actions outside ties (old's two best within ``2 (1e-3 + 1e-4 |best|)``). Writes
``benchmarks/results/lookahead_speed.json``.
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
from torchrl_ctfde.evaluation import reset_instances
from torchrl_ctfde.planners import LookaheadIFDSPolicy
from torchrl_ctfde.planners.lookahead_kernels import rollout_scores

CHANGE_INTERVAL, N_TARGETS, MODE = 15, 4, "ctfde"
RTOL, ATOL = 1e-4, 1e-3


def _timed(fn, *args) -> float:
    t0 = time.perf_counter()
    fn(*args)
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
    wide_seeds = [s for s in seeds for _ in range(A)]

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
    policy.scores(snapshots[0][1]), rollout_scores(policy, snapshots[0][1])
    _env_block(serial_env, seeds, 2), _env_block(wide, wide_seeds, 1)
    blocks = {"new": lambda s: _timed(policy.scores, s), "old": lambda s: _timed(rollout_scores, policy, s),
              "env": lambda s: _env_block(wide, wide_seeds, horizon),
              "env_serial": lambda s: _env_block(serial_env, seeds, horizon * A)}
    per_state = []
    for step, state in snapshots:
        times = {k: [] for k in blocks}
        for _ in range(repeats):  # interleaved rounds
            for k, block in blocks.items():
                times[k].append(block(state))
        new, old = policy.scores(state), rollout_scores(policy, state)
        untied, differ = _same_choices(new, old)
        per_state.append({
            "step": step, **{f"{k}_s": statistics.median(v) for k, v in times.items()},
            "parked": int(state["agents", "info", "reached"].sum()), "untied_states": untied,
            "different_choices": differ, "max_abs_score_diff": float((new - old).abs().max()),
        })
    total = {k: sum(s[f"{k}_s"] for s in per_state) for k in blocks}
    S, labelled = len(per_state), envs * n_uavs * len(per_state)

    def both(f):
        return {k: f(total[k]) for k in ("new", "old")}

    return {
        "n_uavs": n_uavs, "envs": envs, "candidates": A, "horizon": horizon, "states": S,
        "imagined_uav_steps_per_decision": envs * n_uavs * A * horizon,
        "decision_s": both(lambda t: t / S), "env_s": total["env"] / S, "env_serial_s": total["env_serial"] / S,
        "uav_states_per_s": both(lambda t: labelled / t), "us_per_uav_state": both(lambda t: 1e6 * t / labelled),
        "ratio_to_env": both(lambda t: t / total["env"]),
        "ratio_to_env_serial": both(lambda t: t / total["env_serial"]),
        "speedup": total["old"] / total["new"],
        **{k: sum(s[k] for s in per_state) for k in ("different_choices", "untied_states")},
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
    for flag, default in (("--envs", 64), ("--seed", 50000), ("--states", 5), ("--every", 10), ("--repeats", 5),
                          ("--horizon", 10), ("--big-states", 2), ("--big-repeats", 3)):
        parser.add_argument(flag, type=int, default=default)
    parser.add_argument("--sizes", type=int, nargs="*", default=[12, 24])
    parser.add_argument("--out", default=str(Path(__file__).parent / "results" / "lookahead_speed.json"))
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    load_before = os.getloadavg()
    rows = [bench_size(n, args.envs, args.seed, states, args.every, repeats, args.horizon) for n, states, repeats
            in [(6, args.states, args.repeats)] + [(n, args.big_states, args.big_repeats) for n in args.sizes]]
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
