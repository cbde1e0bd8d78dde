"""The non-learning bar and ceiling: fixed, tuned-constant and lookahead IFDS on held-out instances.

    python benchmarks/ifds_baselines.py                      # U6/V15, 32 tuning + 100 held-out instances, both tangent frames
    python benchmarks/ifds_baselines.py --frames obstacle --eval-instances 20

For each tangent frame (``obstacle``, the default IFDS, and ``world``, the ablation) the
tuned constant is picked by :meth:`TunedIFDSPolicy.tune` (5x5x5 grid, one batched env) on the
tuning seeds, then the fixed mid-point, the tuned constant and :class:`LookaheadIFDSPolicy` fly
the same held-out seeds (CTFDE planning, batched, every env replaying its seeded instance), with
ORCA-3D on the same instances as the practitioners' reference. Ti. is the tables' per-instance
time, measured with the serial table runner on the first ``--time-instances`` held-out instances.
Writes ``benchmarks/results/ifds_baselines.json`` and the tuned actions with their grid scores
(``benchmarks/results/tuned_ifds/u<n>_v<V>_<frame>.json``).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import torch

from provenance import source_commit
from torchrl_ctfde.envs import ScenarioConfig, UAVPathfindingEnv
from torchrl_ctfde.evaluation import PolicyMethod, episode_summary, evaluate, make_instances, reset_instances
from torchrl_ctfde.planners import FixedIFDSPolicy, LookaheadIFDSPolicy, ORCAPlanner, TunedIFDSPolicy

RESULTS = Path(__file__).parent / "results"


def _stats(values) -> dict:
    v = np.asarray(values, dtype=float)
    half = 1.96 * v.std(ddof=1) / np.sqrt(len(v)) if len(v) > 1 else float("nan")
    return {"mean": float(v.mean()), "ci95": float(half)}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--n-uavs", type=int, default=6)
    p.add_argument("--interval", type=int, default=15, help="change interval V")
    p.add_argument("--frames", nargs="+", default=["obstacle", "world"], choices=["obstacle", "world"])
    p.add_argument("--tune-instances", type=int, default=32)
    p.add_argument("--tune-seed", type=int, default=20000)
    p.add_argument("--eval-instances", type=int, default=100)
    p.add_argument("--eval-seed", type=int, default=10000)
    p.add_argument("--time-instances", type=int, default=10)
    p.add_argument("--max-steps", type=int, default=500)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--out", type=Path, default=RESULTS)
    args = p.parse_args(argv)
    if min(args.tune_instances, args.eval_instances, args.time_instances) < 1:
        p.error("--tune-instances, --eval-instances and --time-instances must be >= 1")
    torch.set_num_threads(args.threads)
    tune_seeds = list(range(args.tune_seed, args.tune_seed + args.tune_instances))
    eval_seeds = list(range(args.eval_seed, args.eval_seed + args.eval_instances))
    if set(tune_seeds) & set(eval_seeds):
        p.error("tuning and evaluation seeds overlap")
    n, V = args.n_uavs, args.interval
    env_kwargs = dict(n_uavs=n, n_targets=min(4, n), change_interval=V, max_steps=args.max_steps, mode="ctfde")
    time_specs = make_instances(args.time_instances, n_uavs=n, change_interval=V, base_seed=args.eval_seed,
                                max_steps=args.max_steps)
    rows, per_instance = [], {}

    def record(name, frame, out, seconds, ti):
        key = f"{name} [{frame}]"
        per_instance[key] = {k: out[k].tolist() for k in ("return", "success", "collisions", "steps")}
        row = {"method": name, "frame": frame, "batched_s": seconds, "ti": ti,
               **{k: _stats(out[k].tolist()) for k in ("return", "success", "collisions", "steps")}}
        rows.append(row)
        print(f"{key:>28} | return {row['return']['mean']:7.2f} ± {row['return']['ci95']:4.2f} | "
              f"success {row['success']['mean']:.3f} | Co {row['collisions']['mean']:.3f} | "
              f"steps {row['steps']['mean']:5.1f} | Ti {ti:.3f} s | batched {seconds:.0f} s", flush=True)

    tuned_out = {}
    for frame in args.frames:
        cfg = ScenarioConfig(tangent_frame=frame)
        t0 = time.perf_counter()
        tuned = TunedIFDSPolicy.tune(tune_seeds, n_uavs=n, change_interval=V, max_steps=args.max_steps,
                                     scenario=cfg, progress=False)
        tuned.scores.update(tuning_seconds=time.perf_counter() - t0, tangent_frame=frame, max_steps=args.max_steps)
        tuned.save(args.out / "tuned_ifds" / f"u{n}_v{V}_{frame}.json")
        tuned_out[frame] = {"action": tuned.action.tolist(), "score": max(tuned.scores["score"]),
                            "tuning_seconds": tuned.scores["tuning_seconds"]}
        print(f"[{frame}] tuned action {tuple(round(a, 3) for a in tuned.action.tolist())} "
              f"(grid score {max(tuned.scores['score']):.2f}, {tuned.scores['tuning_seconds']:.0f} s)", flush=True)
        env = UAVPathfindingEnv(num_envs=len(eval_seeds), scenario=cfg, seed=0, **env_kwargs)
        for name, policy in (("IFDS (fixed)", FixedIFDSPolicy()), ("IFDS (tuned)", tuned),
                             ("IFDS (lookahead)", LookaheadIFDSPolicy(cfg, mode="ctfde"))):
            t0 = time.perf_counter()
            out = episode_summary(env, policy, tensordict=reset_instances(env, eval_seeds))
            seconds = time.perf_counter() - t0
            specs = [dataclasses.replace(s, scenario=cfg) for s in time_specs]
            timed = evaluate(PolicyMethod(policy, name=name, mode="ctfde"), specs, progress=False)
            record(name, frame, out, seconds, float(np.mean([r["time"] for r in timed])))
    specs = make_instances(args.eval_instances, n_uavs=n, change_interval=V, base_seed=args.eval_seed,
                           max_steps=args.max_steps)
    t0 = time.perf_counter()
    orca = evaluate(ORCAPlanner(), specs, progress=False)
    out = {k: torch.tensor([r[k] for r in orca]) for k in ("return", "success", "collisions", "steps")}
    record("ORCA-3D", "-", out, time.perf_counter() - t0, float(np.mean([r["time"] for r in orca[:args.time_instances]])))

    result = {
        "commit": source_commit(), "args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
        "tuned": tuned_out, "rows": rows, "per_instance": per_instance,
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "ifds_baselines.json").write_text(json.dumps(result, indent=1))
    print(f"wrote {args.out / 'ifds_baselines.json'}")


if __name__ == "__main__":
    main()
