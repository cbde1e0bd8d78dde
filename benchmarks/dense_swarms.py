"""Dense swarms: the lookahead with and without its separation barrier, beside the tuned constant and ORCA-3D.

    python benchmarks/dense_swarms.py                                  # U12/U24/U48 x V5/V10/V15, 10 instances
    python benchmarks/dense_swarms.py --tune-instances-at 24 8 --tune-instances-at 48 8   # cheaper tuning
    python benchmarks/dense_swarms.py --sizes 24 --speeds 15 --instances 3   # a quick look

Every method flies the same held-out instances (seeds from ``--seed``, the scene of
:func:`~torchrl_ctfde.evaluation.heldout_spec`, ``--max-steps`` steps) in CTFDE planning. Rows:
the tuned constant (:func:`~torchrl_ctfde.evaluation.tuned_constant_in` on 32 tuning instances, or
``--tune-instances-at``'s count, cached in ``results/tuned_ifds[_t<count>]/``), ORCA-3D, the lookahead (``safety_margin=None``) and the safe lookahead
(``--safety-margin``, ``--safety-rate``). Columns per cell, means over instances: success
(every UAV home), return per UAV, Co. (contact onsets per instance), per-agent safety rate (the
share of UAVs whose ``("agents", "info", "collision")`` stays 0 at every step of the episode: they
never touch another UAV nor enter a hazard), goal-reaching rate (the share of UAVs in their target
area when the episode ends) and decision ms per UAV-step (the method's wall time, policy calls or
ORCA plans, over the UAV-steps of the episodes not yet ended). The refined safe lookahead adds
``refine_actions=action_grid(--refine-grid)``: the UAVs with no safe candidate in the 27-action
grid search the finer grid too. Writes ``results/dense_swarms.json``
(after every cell) and ``results/dense_swarms.md``, with the commit.
"""
from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from provenance import source_commit
from torchrl_ctfde.evaluation import (
    PolicyMethod, ci95, episode_summary, evaluate_instance, heldout_spec, reset_instances, tuned_constant_in)
from torchrl_ctfde.planners import LookaheadIFDSPolicy, ORCAPlanner, action_grid

RESULTS = Path(__file__).resolve().parent / "results"
METHODS = ("IFDS (tuned)", "ORCA-3D", "IFDS (lookahead)", "IFDS (safe lookahead)", "IFDS (refined safe lookahead)")
COLUMNS = ("success", "return", "collisions", "safety_rate", "goal_rate", "decision_ms")


def fly_policy(method: PolicyMethod, spec, seeds) -> dict:
    """Per-instance columns of a policy flying all ``seeds`` in one batched env."""
    env = method.make_env(spec, num_envs=len(seeds))
    touched = torch.zeros(len(seeds), spec.n_uavs, dtype=torch.bool)
    clock, uav_steps = [0.0], [0]

    def policy(td):
        t0 = time.perf_counter()
        td = method.policy(td)
        clock[0] += time.perf_counter() - t0
        return td

    def on_step(td, flying):
        touched.logical_or_(td.get(("next", "agents", "info", "collision"))[..., 0].gt(0) & flying.unsqueeze(-1))
        uav_steps[0] += int(flying.sum()) * spec.n_uavs

    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        out = episode_summary(env, policy, tensordict=reset_instances(env, seeds), on_step=on_step)
    return {"success": out["success"].numpy(), "return": out["return"].numpy(),
            "collisions": out["collisions"].numpy(), "safety_rate": (~touched).float().mean(-1).numpy(),
            "goal_rate": out["reached_fraction"].numpy(),
            "decision_ms": np.full(len(seeds), 1e3 * clock[0] / max(uav_steps[0], 1))}


def fly_planner(planner, spec, seeds) -> dict:
    """Per-instance columns of a planner flying ``seeds`` one after another."""
    cols = {k: [] for k in COLUMNS}
    for s in seeds:
        row, rollout = evaluate_instance(planner, replace(spec, seed=s), return_rollout=True, raise_errors=True)
        touched = rollout.get(("next", "agents", "info", "collision"))[0, ..., 0].gt(0).any(0)
        for k, v in (("success", row["success"]), ("return", row["return"]), ("collisions", row["collisions"]),
                     ("safety_rate", float((~touched).float().mean())), ("goal_rate", row["reached_fraction"]),
                     ("decision_ms", 1e3 * row["time"] / (row["steps"] * spec.n_uavs))):
            cols[k].append(v)
    return {k: np.asarray(v, dtype=float) for k, v in cols.items()}


def build(name: str, args, spec):
    if name == "IFDS (tuned)":
        tuned = tuned_constant_in(args.out, spec, dict(args.tune_instances_at).get(spec.n_uavs, 32))
        return PolicyMethod(tuned, name=name, mode="ctfde")
    if name == "ORCA-3D":
        return ORCAPlanner()
    margin = args.safety_margin if "safe" in name else None
    refine = action_grid(args.refine_grid) if name == "IFDS (refined safe lookahead)" else None
    policy = LookaheadIFDSPolicy(spec.scenario, mode="ctfde", safety_margin=margin, safety_rate=args.safety_rate,
                                 refine_actions=refine)
    return PolicyMethod(policy, name=name, mode="ctfde")


def markdown(result: dict) -> str:
    lines = [f"# Dense swarms ({result['instances']} held-out instances per cell from seed {result['seed']}, "
             f"{result['max_steps']} steps)", "",
             f"Command: `{result['command']}` at commit `{result['commit']}`. Mean over instances (return per UAV "
             "with its 95% interval); Co. = contact onsets per instance; safety = share of UAVs that never touch a "
             "UAV or a hazard; goal = share of UAVs home at the end; ms = decision time per UAV-step.", "",
             "| UAVs | V | method | success | return per UAV | Co. | safety | goal | ms/UAV-step |",
             "|---:|---:|---|---:|---:|---:|---:|---:|---:|"]
    for c in result["cells"]:
        r = c["return"]
        lines.append(f"| {c['n_uavs']} | {c['V']} | {c['method']} | {c['success']:.2f} | {r['mean']:.1f} ± "
                     f"{r['ci95']:.1f} | {c['collisions']:.2f} | {c['safety_rate']:.3f} | {c['goal_rate']:.3f} | "
                     f"{c['decision_ms']:.3f} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[12, 24, 48], help="swarm sizes (UAVs)")
    p.add_argument("--speeds", type=int, nargs="+", default=[5, 10, 15], help="hazard change intervals V")
    p.add_argument("--instances", type=int, default=10, help="held-out instances per cell")
    p.add_argument("--instances-at", type=int, nargs=2, action="append", default=[], metavar=("UAVS", "COUNT"),
                   help="another instance count for one swarm size, e.g. --instances-at 48 6")
    p.add_argument("--tune-instances-at", type=int, nargs=2, action="append", default=[], metavar=("UAVS", "COUNT"),
                   help="tune the constant of one swarm size on COUNT instances from seed 20,000 (default 32)")
    p.add_argument("--seed", type=int, default=10_000, help="first held-out instance")
    p.add_argument("--max-steps", type=int, default=500)
    p.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    p.add_argument("--safety-margin", type=float, default=0.1, help="the safe lookahead's safety_margin")
    p.add_argument("--safety-rate", type=float, default=0.5, help="the safe lookahead's safety_rate")
    p.add_argument("--refine-grid", type=int, default=5,
                   help="the refined safe lookahead's fine grid: COUNT values per action component (>= 2)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", type=Path, default=RESULTS)
    args = p.parse_args(argv)
    counts = dict(args.instances_at)
    if min([args.instances, *counts.values(), *dict(args.tune_instances_at).values()]) < 1 or min(args.sizes) < 2 or min(args.speeds) < 1:
        p.error("--instances must be >= 1, --sizes >= 2 and --speeds >= 1")
    if args.refine_grid < 2:
        p.error(f"--refine-grid must be >= 2, got {args.refine_grid}")
    LookaheadIFDSPolicy(safety_margin=args.safety_margin, safety_rate=args.safety_rate)  # a bad value fails here
    torch.set_num_threads(args.threads)
    args.out.mkdir(parents=True, exist_ok=True)
    cmd = "python benchmarks/dense_swarms.py " + shlex.join(argv if argv is not None else sys.argv[1:])
    result = {"command": cmd.strip(), "commit": source_commit(), "seed": args.seed, "instances": args.instances,
              "instances_at": counts, "tune_instances_at": dict(args.tune_instances_at), "max_steps": args.max_steps, "safety_margin": args.safety_margin,
              "safety_rate": args.safety_rate, "refine_grid": args.refine_grid, "cells": []}
    for n in args.sizes:
        seeds = list(range(args.seed, args.seed + counts.get(n, args.instances)))
        for V in args.speeds:
            spec = heldout_spec(max_steps=args.max_steps, n_uavs=n, change_interval=V)
            for name in args.methods:
                t0 = time.perf_counter()
                method = build(name, args, spec)
                got = (fly_policy if isinstance(method, PolicyMethod) else fly_planner)(method, spec, seeds)
                cell = {"n_uavs": n, "V": V, "method": name, "instances": len(seeds), "return": ci95(got["return"]),
                        **{k: float(got[k].mean()) for k in COLUMNS if k != "return"},
                        "per_instance": {k: got[k].tolist() for k in COLUMNS}}
                result["cells"].append(cell)
                print(f"U{n} V{V} {name}: success {cell['success']:.2f} return {cell['return']['mean']:.1f} "
                      f"Co {cell['collisions']:.2f} safety {cell['safety_rate']:.3f} goal {cell['goal_rate']:.3f} "
                      f"{cell['decision_ms']:.3f} ms ({time.perf_counter() - t0:.0f}s)", flush=True)
                (args.out / "dense_swarms.json").write_text(json.dumps(result, indent=1))
    md = markdown(result)
    (args.out / "dense_swarms.md").write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
