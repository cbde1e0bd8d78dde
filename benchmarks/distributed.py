"""collector=ray and the tables' Ray backend against their one-machine counterparts, in one run.

    python benchmarks/distributed.py                          # about 6 minutes on the 2-core machine
    python benchmarks/distributed.py --iterations 2 --instances 2

Part 1, the default training (CTFDE-MPC, U6/V15, 16 envs, 1,600 frames and 32 gradient steps per
iteration, one torch thread per process) with the single collector, ``collector=multi`` (2
processes) and ``collector=ray`` (2 actors, local loopback-only Ray, 2 CPUs): start-up (building the
collector, Ray too, and its first batch); collection frames/s over ``--iterations`` batches, the
policy fixed; whole iterations as ``torchrl_ctfde.training.train`` runs them (collect, extend the
buffer, ``gradient_updates`` with the model-based targets, noise annealing, for multi and ray
``update_policy_weights_()``), frames/s and the split.

Part 2, the tables' runner on ``--instances`` U6/V15 instances of IFDS (fixed), ORCA-3D and ACO
(``table1.py``'s settings): serial, then the Ray backend (2 CPUs, its start-up timed apart), and
how many rows are identical (Ti. apart; ACO's 2 s budget per plan can change rows under load).

Prints a table and writes ``benchmarks/results/distributed.json``.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from pathlib import Path

import torch

from provenance import source_commit
from torchrl_ctfde.config import register_configs
from torchrl_ctfde.evaluation import EvaluationTask, PolicyMethod, evaluate_tasks, make_instances
from torchrl_ctfde.planners import ACOPlanner, FixedIFDSPolicy, ORCAPlanner
from torchrl_ctfde.ray_runtime import init_local_ray, require_ray
from torchrl_ctfde.training import load_train_config, build_collector, build_components, build_env
from torchrl_ctfde.training.maddpg import gradient_updates

RESULTS = Path(__file__).parent / "results"
KINDS = ("single", "multi", "ray")


def _config(kind: str, args):
    register_configs()
    overrides = [f"collector={kind}", f"env.num_envs={args.num_envs}",
                 f"collector.frames_per_batch={args.frames_per_batch}", "collector.init_random_frames=0"]
    if kind != "single":
        overrides.append(f"collector.num_workers={args.workers}")
    if kind == "ray":
        overrides.append(f"collector.ray_num_cpus={args.workers}")
    return load_train_config(*overrides)


def measure_training(kind: str, args) -> dict:
    """Start-up, collection and whole-iteration timings of one collector kind."""
    cfg = _config(kind, args)
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(0)
    env = build_env(cfg.env, cfg.algo, seed=0)
    parts = build_components(cfg, env)
    parts.use_model_targets()  # the steady state of CTFDE-MPC: model-based multi-step targets
    fpb = cfg.collector.frames_per_batch
    t0 = time.perf_counter()
    collector = build_collector(cfg, env, parts.policy, fpb * (1 + 2 * args.iterations), seed=0)
    built = time.perf_counter() - t0
    batches = iter(collector)
    first = next(batches)
    startup = time.perf_counter() - t0
    parts.buffer.extend(first.reshape(-1))
    collect = []
    for _ in range(args.iterations):
        t = time.perf_counter()
        batch = next(batches)
        collect.append(time.perf_counter() - t)
        parts.buffer.extend(batch.reshape(-1))
    split = {"collect": [], "buffer": [], "update": [], "anneal": [], "push": []}
    for _ in range(args.iterations):
        t = [time.perf_counter()]
        batch = next(batches)
        t.append(time.perf_counter())
        parts.buffer.extend(batch.reshape(-1))
        t.append(time.perf_counter())
        gradient_updates(cfg, parts, train_actor=True)
        t.append(time.perf_counter())
        parts.exploration.step(batch.numel())
        t.append(time.perf_counter())
        if kind != "single":
            collector.update_policy_weights_()
        t.append(time.perf_counter())
        for k, a, b in zip(split, t, t[1:]):
            split[k].append(b - a)
    collector.shutdown()
    iteration = [sum(parts_) for parts_ in zip(*split.values())]
    return {
        "kind": kind, "workers": 1 if kind == "single" else args.workers, "frames_per_batch": fpb,
        "build_s": built, "startup_s": startup,
        "collect_fps": fpb * len(collect) / sum(collect), "collection_phase_s": collect,
        "iteration_fps": fpb * len(iteration) / sum(iteration), "iteration_s": iteration,
        **{f"{k}_s": sum(v) / len(v) for k, v in split.items()},
    }


def _table_tasks(args):
    specs = make_instances(args.instances, n_uavs=6, change_interval=15, base_seed=1000, max_steps=args.max_steps)
    methods = [
        (PolicyMethod(FixedIFDSPolicy(), name="IFDS (fixed)", mode="ctfde"), "IFDS (fixed)"),
        (ORCAPlanner(), "ORCA-3D"),
        (ACOPlanner(n_iterations=10, n_ants=24, seed=1000), "ACO"),  # table1.py's defaults
    ]
    return [EvaluationTask(m, s, name) for m, name in methods for s in specs]


def _nan(x) -> bool:
    return isinstance(x, float) and math.isnan(x)


def _same(a: dict, b: dict) -> bool:
    """The rows are equal but for ``time`` (NaN equal to NaN)."""
    return all(a[k] == b[k] or (_nan(a[k]) and _nan(b[k])) for k in a if k != "time")


def measure_tables(args) -> dict:
    """The serial backend, then the Ray backend on the same tasks."""
    torch.set_num_threads(1)
    tasks = _table_tasks(args)
    t0 = time.perf_counter()
    serial = evaluate_tasks(tasks, threads=1)
    serial_s = time.perf_counter() - t0
    ray = require_ray("the Ray backend")
    t0 = time.perf_counter()
    started = init_local_ray(num_cpus=args.workers)
    ray_start = time.perf_counter() - t0
    try:
        t0 = time.perf_counter()
        remote = evaluate_tasks(tasks, backend="ray", threads=1)
        ray_s = time.perf_counter() - t0
    finally:
        if started:
            ray.shutdown()
    per_method = {}
    for task, a, b in zip(tasks, serial, remote):
        m = per_method.setdefault(task.key()[0], {"serial_ti_s": 0.0, "ray_ti_s": 0.0, "instances": 0, "identical": 0})
        for k, x in (("serial_ti_s", a["time"]), ("ray_ti_s", b["time"]), ("instances", 1), ("identical", _same(a, b))):
            m[k] += x
    return {
        "tasks": len(tasks), "instances": args.instances, "max_steps": args.max_steps, "cpus": args.workers,
        "serial_s": serial_s, "ray_startup_s": ray_start, "ray_tasks_s": ray_s, "ray_total_s": ray_start + ray_s,
        "speedup_tasks": serial_s / ray_s, "speedup_total": serial_s / (ray_start + ray_s),
        "identical_rows": all(_same(a, b) for a, b in zip(serial, remote)),
        "errors": sum(bool(r["error"]) for r in serial + remote), "per_method": per_method,
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--iterations", type=int, default=4, help="timed iterations per phase and collector")
    p.add_argument("--workers", type=int, default=2, help="workers of multi and ray, CPUs of the local Ray")
    p.add_argument("--num-envs", type=int, default=16)
    p.add_argument("--frames-per-batch", type=int, default=1600)
    p.add_argument("--instances", type=int, default=6, help="U6/V15 instances per method of the table part")
    p.add_argument("--max-steps", type=int, default=500, help="episode limit of the table part")
    p.add_argument("--kinds", nargs="+", choices=KINDS, default=list(KINDS))
    p.add_argument("--skip-tables", action="store_true")
    p.add_argument("--out", type=Path, default=RESULTS / "distributed.json")
    args = p.parse_args(argv)
    if min(args.iterations, args.workers, args.instances, args.max_steps) < 1:
        p.error("--iterations, --workers, --instances and --max-steps must be >= 1")
    load_before = os.getloadavg()
    t_run = time.perf_counter()
    training = []
    for kind in args.kinds:
        row = measure_training(kind, args)
        training.append(row)
        print(f"{kind}: collection {row['collect_fps']:.0f} frames/s, iteration {row['iteration_fps']:.0f} frames/s, "
              f"start-up {row['startup_s']:.1f} s", flush=True)
    tables = None if args.skip_tables else measure_tables(args)
    load_after = os.getloadavg()
    base = next((r for r in training if r["kind"] == "single"), training[0])
    print(f"\n{'collector':>9} {'workers':>7} {'start-up s':>10} {'collect f/s':>11} {'x single':>8} "
          f"{'iteration f/s':>13} {'x single':>8} {'collect s':>9} {'update s':>8} {'anneal s':>8} {'push s':>7}")
    for r in training:
        print(f"{r['kind']:>9} {r['workers']:>7} {r['startup_s']:>10.1f} {r['collect_fps']:>11.0f} "
              f"{r['collect_fps'] / base['collect_fps']:>8.2f} {r['iteration_fps']:>13.0f} "
              f"{r['iteration_fps'] / base['iteration_fps']:>8.2f} {r['collect_s']:>9.2f} {r['update_s']:>8.2f} "
              f"{r['anneal_s']:>8.2f} {r['push_s']:>7.3f}")
    if tables is not None:
        print(f"\ntables' runner, {tables['tasks']} tasks ({tables['instances']} U6/V15 instances x IFDS (fixed), "
              f"ORCA-3D, ACO; max {tables['max_steps']} steps):")
        print(f"  serial {tables['serial_s']:.1f} s | ray ({tables['cpus']} CPUs) {tables['ray_tasks_s']:.1f} s "
              f"+ start-up {tables['ray_startup_s']:.1f} s | speed-up {tables['speedup_tasks']:.2f}x "
              f"({tables['speedup_total']:.2f}x with start-up) | rows identical (Ti. apart): {tables['identical_rows']}")
        for name, m in tables["per_method"].items():
            print(f"  {name}: {m['identical']}/{m['instances']} rows identical; summed Ti. serial {m['serial_ti_s']:.1f} s, "
                  f"ray {m['ray_ti_s']:.1f} s")
    print(f"\nload average {load_before[0]:.2f} before, {load_after[0]:.2f} after; "
          f"{time.perf_counter() - t_run:.0f} s in all")
    import ray

    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({
        "source_commit": source_commit(), "torch": torch.__version__, "ray": ray.__version__,
        "machine": f"{platform.machine()}, {os.cpu_count()} CPUs", "load_average_before": load_before,
        "load_average_after": load_after, "args": {k: str(v) for k, v in vars(args).items()},
        "training": training, "tables": tables,
    }, indent=2))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
