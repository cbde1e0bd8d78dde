"""The README's main job against the tuned constant: wall time and held-out return of its actor.

    python benchmarks/main_job.py                       # runs the README's main job, then evaluates
    python benchmarks/main_job.py --run outputs/<date>/<time>   # evaluate a finished run only
    python benchmarks/main_job.py search.generations=20         # hydra overrides instead of the README's

Flies the run's ``seed_0/actor.pt`` (the best-validation actor) and ``actor_final.pt`` on
``--instances`` held-out instances (seeds ``--eval-seed`` on) beside the tuned constant
(:class:`~torchrl_ctfde.planners.TunedIFDSPolicy`, the cache of ``learning.py``), compared
instance by instance (paired 95% interval). Writes ``results/main_job.json``.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import torch

from learning import RESULTS, _fly, _heldout_spec, _reference_env, _tuned, ci95
from provenance import source_commit
from torchrl_ctfde.evaluation import load_actor_checkpoint

ROOT = Path(__file__).resolve().parents[1]
#: the hydra overrides of the README's main job (``python examples/ctfde_mpc.py <these>``; a test keeps them equal)
MAIN_JOB = ("search=cem", "search.generations=30", "logger.eval_instances=100")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", type=Path, default=None, help="a finished run directory (else the main job is run)")
    p.add_argument("--instances", type=int, default=100)
    p.add_argument("--eval-seed", type=int, default=10_000)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", type=Path, default=RESULTS / "main_job.json")
    p.add_argument("overrides", nargs="*", help="hydra overrides of the job to run instead of the README's (not with --run)")
    args = p.parse_args(argv)
    if args.run is not None and args.overrides:
        p.error("overrides shape a new main job: leave them out with --run")
    args.overrides = list(args.overrides or MAIN_JOB) if args.run is None else []
    if args.instances < 1:
        p.error("--instances must be >= 1")
    torch.set_num_threads(args.threads)
    wall = None
    if args.run is None:
        args.run = Path("/tmp") / f"torchrl_ctfde_main_job_{int(time.time())}"
        t0 = time.perf_counter()
        subprocess.run([sys.executable, str(ROOT / "examples" / "ctfde_mpc.py"), f"hydra.run.dir={args.run}",
                        "logger.progress=false", *args.overrides], check=True, cwd=ROOT)
        wall = time.perf_counter() - t0
    run = args.run / "seed_0"
    state = torch.load(run / "checkpoint.pt", weights_only=False)
    seeds = list(range(args.eval_seed, args.eval_seed + args.instances))
    spec = _heldout_spec(int(state["config"]["env"]["max_steps"]),
                         float(state["config"]["env"]["scenario"].get("ifds_margin", 0.0)))
    ref_env = _reference_env(spec, len(seeds))
    tuned = _tuned(RESULTS / "tuned_ifds", spec)
    base = _fly(ref_env, tuned, seeds)["return"]
    out = {"commit": source_commit(), "run": str(args.run), "overrides": args.overrides, "main_job_wall_s": wall,
           "train_wall_s": float(state["wall_time"]), "frames": int(state["frames"]),
           "tuned": {"action": tuned.action.tolist(), "return": ci95(base)}}
    for name in ("actor.pt", "actor_final.pt"):
        m = load_actor_checkpoint(run / name, name=name)
        got = _fly(m.make_env(spec, num_envs=len(seeds)), m.policy, seeds, record_actions=True)
        diff = got["return"] - base
        out[name] = {"return": ci95(got["return"]), "success": float(got["success"].mean()),
                     "collisions": float(got["collisions"].mean()), "paired_vs_tuned": ci95(diff),
                     "relative_vs_tuned": float(diff.mean() / abs(base.mean())),
                     "action_std": got["action_std"], "near_bound": got["near_bound"]}
        print(f"{name}: return {got['return'].mean():.2f} against tuned {base.mean():.2f} "
              f"(paired {diff.mean():+.2f} ± {ci95(diff)['ci95']:.2f}), success {got['success'].mean():.2f}, "
              f"Co {got['collisions'].mean():.2f}", flush=True)
    args.out.write_text(json.dumps(out, indent=2))
    print(f"main job {wall or float('nan'):.0f} s wall, {out['train_wall_s']:.0f} s training; wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
