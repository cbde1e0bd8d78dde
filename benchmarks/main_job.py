"""The README's main job against the tuned constant: wall time and held-out return of its actor.

    python benchmarks/main_job.py                       # runs the README's main job, then evaluates
    python benchmarks/main_job.py --run outputs/<date>/<time>   # evaluate a finished run only
    python benchmarks/main_job.py search.generations=20         # hydra overrides instead of the README's

The job is the README's first ``python examples/ctfde_mpc.py`` command (read from README.md, so
the two cannot drift). Flies the run's ``seed_0/actor.pt`` (the best-validation actor) and
``actor_final.pt`` on ``--instances`` held-out instances (seeds ``--eval-seed`` on) beside the
constant tuned with the run's IFDS margin (:func:`~torchrl_ctfde.evaluation.tuned_constant`),
paired per instance. Writes ``results/main_job.json``.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import torch

from provenance import source_commit
from torchrl_ctfde.evaluation import PolicyMethod, fly, heldout_spec, load_actor_checkpoint, paired_row, tuned_constant

ROOT = Path(__file__).resolve().parents[1]
RESULTS = Path(__file__).parent / "results"
ENTRY = "python examples/ctfde_mpc.py"


def readme_main_job(readme: Path = ROOT / "README.md") -> list:
    """The hydra overrides of the main job: the README's first ``bash`` block's ``examples/ctfde_mpc.py`` command."""
    block = readme.read_text().split("```bash\n", 1)[-1].split("```", 1)[0]
    line = next((x for x in block.splitlines() if ENTRY in x), None)
    if line is None:
        raise SystemExit(f"{readme}: the first bash block has no '{ENTRY}' command")
    return line.split(ENTRY, 1)[1].split("#", 1)[0].split()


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
    if args.instances < 1:
        p.error("--instances must be >= 1")
    args.overrides = [] if args.run is not None else list(args.overrides or readme_main_job())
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
    env = state["config"]["env"]
    spec = heldout_spec(int(env["max_steps"]), float(env["scenario"].get("ifds_margin", 0.0)))
    tuned = tuned_constant(RESULTS / "tuned_ifds", spec)
    base = fly(PolicyMethod(tuned, mode="ctfde"), spec, seeds)
    out = {"commit": source_commit(), "run": str(args.run), "overrides": args.overrides, "main_job_wall_s": wall,
           "train_wall_s": float(state["wall_time"]), "frames": int(state["frames"]),
           "tuned": {"action": tuned.action.tolist(), **paired_row(base, base["return"])}}
    for name in ("actor.pt", "actor_final.pt"):
        out[name] = row = paired_row(fly(load_actor_checkpoint(run / name), spec, seeds, record_actions=True), base["return"])
        print(f"{name}: return {row['return']['mean']:.2f} against tuned {base['return'].mean():.2f} (paired "
              f"{row['paired_vs_tuned']['mean']:+.2f} ± {row['paired_vs_tuned']['ci95']:.2f}), success "
              f"{row['success']:.2f}, Co {row['collisions']:.2f}", flush=True)
    args.out.write_text(json.dumps(out, indent=2))
    print(f"main job {wall or float('nan'):.0f} s wall, {out['train_wall_s']:.0f} s training; wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
