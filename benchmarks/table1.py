"""Table I of the paper: six UAVs at change intervals V5 / V10 / V15, every method on the same instances.

Rows: RRT* (OMPL), ACO, ORCA-3D (not in the paper), the IFDS baselines flown in CTFDE planning
(fixed: the box mid-point; tuned: a 5x5x5 grid's best constant on ``--tune-instances`` other
instances, cached under ``--out/tuned_ifds/``; tuned, margin: the same with ``--ifds-margin``;
lookahead: the per-step MPC), and the learned rows of ``<checkpoint-dir>/<stem>.pt`` (``LEARNED``),
"not trained yet" without their checkpoint.

Writes ``table1_instances.csv`` (one row per method and instance, streamed as they finish; the
row-shaping arguments in ``table1_instances.json``, which ``--resume`` checks before flying only
the missing rows), ``table1.csv`` (means) and ``table1.md`` (beside the paper's numbers) under
``--out``. ``--backend ray`` flies every (method, instance) as a Ray task, on a local
loopback-only Ray or at ``--ray-address``: the rows of ``serial``, Ti. apart (and RRT* / ACO where
a plan runs into its time budget).

    python benchmarks/table1.py                      # 30 instances per cell: about 30 min (10 took 10 min)
    python benchmarks/table1.py --instances 5        # a quick look
    python benchmarks/table1.py --backend ray        # every instance a Ray task (pip install -e ".[distributed]")
    python benchmarks/table1.py --resume             # after an interruption: only the missing rows
"""
from __future__ import annotations

import argparse
import functools
import json
import sys
import time
from pathlib import Path
from typing import Dict, List, Optional

import torch

from provenance import source_commit
from torchrl_ctfde.envs import ScenarioConfig
from torchrl_ctfde.evaluation import (
    BACKENDS, PAPER_TABLE1, ROW_FIELDS, SUMMARY_FIELDS, EvaluationTask, PolicyMethod, RowLog, evaluate_tasks,
    load_actor_checkpoint, make_instances, markdown_table, not_trained_row, summarize, write_csv)
from torchrl_ctfde.evaluation.backends import row_key
from torchrl_ctfde.planners import (
    ACOPlanner, FixedIFDSPolicy, LookaheadIFDSPolicy, ORCAPlanner, RRTStarPlanner, TunedIFDSPolicy)

RESULTS = Path(__file__).resolve().parent / "results"
PLANNERS = ("RRT*", "ACO", "ORCA-3D", "IFDS (fixed)", "IFDS (tuned)", "IFDS (tuned, margin)", "IFDS (lookahead)")
#: row name -> checkpoint file stem; the IFDS residual search (``algo=ifds_residual_search``) is a
#: residual around the tuned constant searched by the cross-entropy method, the others are gradient-trained
LEARNED = {"Dec-DDPG": "dec_ddpg", "CTPDE": "ctpde", "CTFDE": "ctfde", "CTFDE-MPC": "ctfde_mpc",
           "IFDS residual search": "ifds_residual_search", "Planner-guided (DAgger)": "lookahead_distillation"}


@functools.lru_cache(maxsize=None)
def search_margin() -> float:
    """The IFDS margin that the IFDS residual search trains and flies with (``experiment=residual_search``'s)."""
    from torchrl_ctfde.training import load_train_config

    return float(load_train_config("algo=ifds_residual_search", "experiment=residual_search").env.scenario.ifds_margin)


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
    p.add_argument("--ifds-margin", type=float, default=search_margin(),
                   help="IFDS margin of the 'IFDS (tuned, margin)' row (default: experiment=residual_search's)")
    p.add_argument("--out", type=Path, default=RESULTS)
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--backend", choices=BACKENDS, default="serial",
                   help="serial: one instance after another; ray: every (method, instance) a Ray task")
    p.add_argument("--ray-address", default=None,
                   help="--backend ray: a running Ray cluster (host:port); unset: a local loopback-only Ray")
    p.add_argument("--ray-num-cpus", type=int, default=None, help="--backend ray: CPUs of the local Ray (default: all)")
    p.add_argument("--resume", action="store_true",
                   help="keep the rows already in <name>_instances.csv and fly only the missing ones")


def check_args(args) -> None:
    if args.instances < 1 or args.tune_instances < 1:
        raise SystemExit(f"--instances and --tune-instances must be >= 1, got {args.instances}, {args.tune_instances}")
    try:
        ScenarioConfig(ifds_margin=args.ifds_margin)
    except ValueError as err:
        raise SystemExit(f"--ifds-margin: {err}") from None
    if args.ifds_margin <= 0:
        raise SystemExit(f"--ifds-margin must be > 0 (0 is the 'IFDS (tuned)' row), got {args.ifds_margin}")
    if any(v < 1 for v in args.intervals):
        raise SystemExit(f"--intervals must be >= 1, got {args.intervals}")
    known = set(PLANNERS) | set(LEARNED)
    bad = [m for m in args.methods if m not in known]
    if bad:
        raise SystemExit(f"--methods: unknown {bad}; choose from {sorted(known)}")
    if args.backend != "ray" and (args.ray_address is not None or args.ray_num_cpus is not None):
        raise SystemExit("--ray-address and --ray-num-cpus need --backend ray")
    if args.ray_num_cpus is not None and args.ray_num_cpus < 1:
        raise SystemExit(f"--ray-num-cpus must be >= 1, got {args.ray_num_cpus}")
    if args.ray_address is not None and args.ray_num_cpus is not None:
        raise SystemExit("--ray-num-cpus bounds a local Ray only: leave it unset with --ray-address")


def tuned_ifds(args, n_uavs: int, V: int, margin: float = 0.0) -> TunedIFDSPolicy:
    """A cell's constant tuned (and flown) with IFDS margin ``margin``, cached in ``--out/tuned_ifds/``."""
    path = args.out / "tuned_ifds" / (f"u{n_uavs}_v{V}" + (f"_m{margin:g}" if margin else "") + ".json")
    tuned = TunedIFDSPolicy.load_or_tune(
        path, range(args.tune_seed, args.tune_seed + args.tune_instances), n_uavs=n_uavs, change_interval=V,
        max_steps=args.max_steps, scenario=ScenarioConfig(ifds_margin=margin), progress=not args.no_progress,
    )
    print(f"U{n_uavs} V{V} IFDS (tuned{', margin %g' % margin if margin else ''}): {tuned} "
          f"(tuned in {tuned.scores.get('tuning_seconds', float('nan')):.0f}s, {path.name})", flush=True)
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
    if name == "IFDS (tuned, margin)":
        tuned = tuned_ifds(args, n_uavs, V, args.ifds_margin)
        return PolicyMethod(tuned, name=name, mode="ctfde", policy_scenario={"ifds_margin": tuned.scores["ifds_margin"]})
    if name == "IFDS (lookahead)":
        return PolicyMethod(LookaheadIFDSPolicy(mode="ctfde"), name=name, mode="ctfde")
    path = args.checkpoint_dir / f"{LEARNED[name]}.pt"
    return load_actor_checkpoint(path, name=name) if path.is_file() else None


#: The arguments that shape the instance rows: a resumed table must have been run with the same.
ROW_ARGS = ("seed", "max_steps", "rrt_budget", "aco_iterations", "aco_ants", "tune_instances", "tune_seed", "checkpoint_dir",
            "ifds_margin")


def _row_args(args) -> Dict:
    return {k: str(getattr(args, k)) if k == "checkpoint_dir" else getattr(args, k) for k in ROW_ARGS}


def _open_rows(args, rows_path: Path) -> RowLog:
    """The streamed instance CSV; with ``--resume`` its rows are kept if the row-shaping arguments match."""
    meta = rows_path.with_suffix(".json")
    if args.resume and rows_path.is_file() and meta.is_file():
        before = json.loads(meta.read_text())
        changed = [k for k in ROW_ARGS if before.get(k) != _row_args(args)[k]]
        if changed:
            flags = ", ".join(f"--{k.replace('_', '-')}={before.get(k)!r}" for k in changed)
            raise SystemExit(f"--resume: {rows_path} was made with other {flags}; "
                             "give the same values or run without --resume")
    log = RowLog(rows_path, ROW_FIELDS, resume=args.resume)
    meta.write_text(json.dumps(_row_args(args), indent=1) + "\n")
    return log


def run_cells(args, sizes: List[int], rows_path: Optional[Path] = None) -> tuple[list, list]:
    """Every method on every ``(n_uavs, V)`` cell; returns (instance rows, summary rows).

    With ``rows_path`` the rows stream into that CSV (``--resume``: those there are kept, not flown
    again); it ends with every row in table order.
    """
    torch.set_num_threads(args.threads)
    slots: List = []  # the summary rows' order: a not-trained row, or a (n_uavs, V, method) group
    groups: Dict[tuple, List[EvaluationTask]] = {}
    for n_uavs in sizes:
        for V in args.intervals:
            specs = make_instances(args.instances, n_uavs=n_uavs, change_interval=V, base_seed=args.seed,
                                   max_steps=args.max_steps)
            for name in args.methods:
                method = build_method(name, args, n_uavs, V)
                if method is None:
                    slots.append(not_trained_row(name, n_uavs, V))
                    print(f"U{n_uavs} V{V} {name}: not trained yet", flush=True)
                    continue
                slots.append((n_uavs, V, name))
                groups[(n_uavs, V, name)] = [EvaluationTask(method, spec, name) for spec in specs]
    tasks = [t for ts in groups.values() for t in ts]
    log = _open_rows(args, rows_path) if rows_path is not None else None
    got: Dict[tuple, Dict] = {row_key(r): r for r in log.rows} if log is not None else {}
    todo = [t for t in tasks if t.key() not in got]
    if len(todo) < len(tasks):
        print(f"resume: {len(tasks) - len(todo)} of {len(tasks)} rows kept from {rows_path}", flush=True)
    group_of = {t.key(): g for g, ts in groups.items() for t in ts}
    left = {g: sum(t.key() not in got for t in ts) for g, ts in groups.items()}
    clock = [time.perf_counter()]

    def report(g) -> None:
        s = summarize([got[t.key()] for t in groups[g]])[0]
        now = time.perf_counter()
        print(f"U{g[0]} V{g[1]} {g[2]}: Ti {s['time']:.2f}s Re {s['return_total']:.1f} "
              f"Co {s['collisions']:.2f} success {s['success_rate']:.2f} "
              f"errors {s['errors']} ({now - clock[0]:.0f}s)", flush=True)
        clock[0] = now

    for g, n in left.items():
        if n == 0:
            report(g)

    def on_row(i: int, row: Dict) -> None:
        key = todo[i].key()
        got[key], g = row, group_of[key]
        if log is not None:
            log.append(row)
        left[g] -= 1
        if left[g] == 0:
            report(g)

    evaluate_tasks(todo, backend=args.backend, on_row=on_row, progress=not args.no_progress, threads=args.threads,
                   ray_address=args.ray_address, ray_num_cpus=args.ray_num_cpus)
    if log is not None:
        log.finish([t.key() for t in tasks])
    rows = [got[t.key()] for t in tasks]
    summary = [summarize([got[t.key()] for t in groups[slot]])[0] if isinstance(slot, tuple) else slot for slot in slots]
    return rows, summary


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_common_args(p, instances=30, learned=list(LEARNED))
    args = p.parse_args(argv)
    check_args(args)
    rows, summary = run_cells(args, sizes=[6], rows_path=args.out / "table1_instances.csv")
    write_csv(summary, args.out / "table1.csv", SUMMARY_FIELDS)
    cmd = "python benchmarks/table1.py " + " ".join(argv if argv is not None else sys.argv[1:])
    md = f"# Table I (U6)\n\nCommand: `{cmd.strip()}` at commit `{source_commit()}`\n\n" + markdown_table(summary, PAPER_TABLE1) + "\n"
    (args.out / "table1.md").write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
