"""Table I of the paper: six UAVs at change intervals V5 / V10 / V15, every method on the same instances.

Rows: RRT* (OMPL, APF-biased), ACO (chaotic-polarized-simulated, torch), ORCA-3D (RVO2-3D, not in
the paper), the IFDS baselines flown in CTFDE planning (fixed: the action-box mid-point; tuned:
the best constant of a 5x5x5 grid on ``--tune-instances`` instances disjoint from the table's,
tuned per cell and cached under ``--out/tuned_ifds/``; lookahead: the privileged per-step search,
the ceiling), and the learned Dec-DDPG, CTPDE, CTFDE, CTFDE-MPC when their
checkpoints exist (``<checkpoint-dir>/{dec_ddpg,ctpde,ctfde,ctfde_mpc}.pt``, see
``torchrl_ctfde.evaluation.load_actor_checkpoint``); otherwise those rows say "not trained yet".

Writes ``table1_instances.csv`` (one row per method and instance), ``table1.csv`` (means) and
``table1.md`` (with the paper's numbers alongside) under ``--out``.

    python benchmarks/table1.py                      # 30 instances per cell: about 30 min (10 took 10 min)
    python benchmarks/table1.py --instances 5        # a quick look
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Dict, List

import torch

from provenance import source_commit
from torchrl_ctfde.evaluation import (
    PAPER_TABLE1,
    ROW_FIELDS,
    PolicyMethod,
    SUMMARY_FIELDS,
    evaluate,
    load_actor_checkpoint,
    make_instances,
    markdown_table,
    not_trained_row,
    summarize,
    write_csv,
)
from torchrl_ctfde.planners import (
    ACOPlanner,
    FixedIFDSPolicy,
    LookaheadIFDSPolicy,
    ORCAPlanner,
    RRTStarPlanner,
    TunedIFDSPolicy,
)

RESULTS = Path(__file__).resolve().parent / "results"
PLANNERS = ("RRT*", "ACO", "ORCA-3D", "IFDS (fixed)", "IFDS (tuned)", "IFDS (lookahead)")
LEARNED = {"Dec-DDPG": "dec_ddpg", "CTPDE": "ctpde", "CTFDE": "ctfde", "CTFDE-MPC": "ctfde_mpc"}


def add_common_args(p: argparse.ArgumentParser, instances: int, learned: List[str]) -> None:
    p.add_argument("--instances", type=int, default=instances, help="instances per cell (the paper: 100)")
    p.add_argument("--intervals", type=int, nargs="+", default=[5, 10, 15], help="change intervals V")
    p.add_argument("--methods", nargs="+", default=list(PLANNERS) + learned, help="rows to run")
    p.add_argument("--seed", type=int, default=1000, help="seed of the first instance")
    p.add_argument("--max-steps", type=int, default=500)
    p.add_argument("--checkpoint-dir", type=Path, default=Path(__file__).resolve().parents[1] / "checkpoints")
    p.add_argument("--rrt-budget", type=float, default=0.05, help="RRT* seconds per UAV and plan")
    p.add_argument("--aco-iterations", type=int, default=10)
    p.add_argument("--aco-ants", type=int, default=24)
    p.add_argument("--threads", type=int, default=1,
                   help="torch threads (1: on a shared 2-core machine more threads slow small ops ~10x)")
    p.add_argument("--tune-instances", type=int, default=32, help="tuning instances of IFDS (tuned)")
    p.add_argument("--tune-seed", type=int, default=20000, help="seed of the first tuning instance")
    p.add_argument("--out", type=Path, default=RESULTS)
    p.add_argument("--no-progress", action="store_true")


def build_parser_defaults(argv=()) -> argparse.Namespace:
    """Table I's arguments with their defaults (what the committed tables were run with, but ``--instances``)."""
    p = argparse.ArgumentParser()
    add_common_args(p, instances=30, learned=list(LEARNED))
    return p.parse_args(list(argv))


def check_args(args) -> None:
    if args.instances < 1 or args.tune_instances < 1:
        raise SystemExit(f"--instances and --tune-instances must be >= 1, got {args.instances}, {args.tune_instances}")
    if any(v < 1 for v in args.intervals):
        raise SystemExit(f"--intervals must be >= 1, got {args.intervals}")
    known = set(PLANNERS) | set(LEARNED)
    bad = [m for m in args.methods if m not in known]
    if bad:
        raise SystemExit(f"--methods: unknown {bad}; choose from {sorted(known)}")


def tuned_ifds(args, n_uavs: int, V: int) -> TunedIFDSPolicy:
    """The tuned constant of a cell, from ``--out/tuned_ifds/u<n>_v<V>.json`` or tuned now and saved there."""
    path = args.out / "tuned_ifds" / f"u{n_uavs}_v{V}.json"
    seeds = list(range(args.tune_seed, args.tune_seed + args.tune_instances))
    if path.is_file():
        tuned = TunedIFDSPolicy.load(path)
        if tuned.scores.get("seeds") == seeds and tuned.scores.get("max_steps", args.max_steps) == args.max_steps:
            return tuned
    t0 = time.perf_counter()
    tuned = TunedIFDSPolicy.tune(seeds, n_uavs=n_uavs, change_interval=V, max_steps=args.max_steps,
                                 progress=not args.no_progress)
    tuned.scores["max_steps"] = args.max_steps
    tuned.scores["tuning_seconds"] = time.perf_counter() - t0
    tuned.save(path)
    print(f"U{n_uavs} V{V} IFDS (tuned): {tuned} in {tuned.scores['tuning_seconds']:.0f}s", flush=True)
    return tuned


def build_method(name: str, args, n_uavs: int = 6, V: int = 15):
    """The method object for a row name, or ``None`` for a learned method without checkpoint."""
    if name == "RRT*":
        return RRTStarPlanner(time_budget=args.rrt_budget, seed=args.seed)
    if name == "ACO":
        return ACOPlanner(n_iterations=args.aco_iterations, n_ants=args.aco_ants, seed=args.seed)
    if name == "ORCA-3D":
        return ORCAPlanner()
    if name == "IFDS (fixed)":
        return PolicyMethod(FixedIFDSPolicy(), name=name, mode="ctfde")
    if name == "IFDS (tuned)":
        return PolicyMethod(tuned_ifds(args, n_uavs, V), name=name, mode="ctfde")
    if name == "IFDS (lookahead)":
        return PolicyMethod(LookaheadIFDSPolicy(mode="ctfde"), name=name, mode="ctfde")
    path = args.checkpoint_dir / f"{LEARNED[name]}.pt"
    return load_actor_checkpoint(path, name=name) if path.is_file() else None


def run_cells(args, sizes: List[int]) -> tuple[list, list]:
    """Every method on every ``(n_uavs, V)`` cell; returns (instance rows, summary rows)."""
    torch.set_num_threads(args.threads)
    rows: List[Dict] = []
    summary: List[Dict] = []
    for n_uavs in sizes:
        for V in args.intervals:
            specs = make_instances(args.instances, n_uavs=n_uavs, change_interval=V, base_seed=args.seed,
                                   max_steps=args.max_steps)
            for name in args.methods:
                method = build_method(name, args, n_uavs, V)
                if method is None:
                    summary.append(not_trained_row(name, n_uavs, V))
                    print(f"U{n_uavs} V{V} {name}: not trained yet", flush=True)
                    continue
                t0 = time.perf_counter()
                got = evaluate(method, specs, name=name, progress=not args.no_progress)
                rows.extend(got)
                summary.extend(summarize(got))
                s = summary[-1]
                print(f"U{n_uavs} V{V} {name}: Ti {s['time']:.2f}s Re {s['return_total']:.1f} "
                      f"Co {s['collisions']:.2f} success {s['success_rate']:.2f} "
                      f"errors {s['errors']} ({time.perf_counter() - t0:.0f}s)", flush=True)
    return rows, summary


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_common_args(p, instances=30, learned=list(LEARNED))
    args = p.parse_args(argv)
    check_args(args)
    rows, summary = run_cells(args, sizes=[6])
    write_csv(rows, args.out / "table1_instances.csv", ROW_FIELDS)
    write_csv(summary, args.out / "table1.csv", SUMMARY_FIELDS)
    cmd = "python benchmarks/table1.py " + " ".join(argv if argv is not None else sys.argv[1:])
    md = f"# Table I (U6)\n\nCommand: `{cmd.strip()}` at commit `{source_commit()}`\n\n" + markdown_table(summary, PAPER_TABLE1) + "\n"
    (args.out / "table1.md").write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
