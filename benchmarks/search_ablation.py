"""Finished multi-seed runs side by side: each seed's actors on held-out instance sets, paired against the tuned constant.

    python benchmarks/search_ablation.py --runs none=outputs/a log8=outputs/b --eval-seeds 10000 30000 \
        --out benchmarks/results/search_ablation.json

Each ``--runs LABEL=DIR`` is a run directory of ``examples/ctfde_mpc.py`` with ``seed_<s>/``
subdirectories (several seeds: ``seeds=[0,1,2,3,4]``). Every seed's ``actor.pt`` (the
validation's choice) and ``actor_final.pt`` (the last actor) fly ``--instances`` U6/V15
instances from each ``--eval-seeds`` start (10,000: the held-out set of ``learning.py``),
beside the tuned constant (the cache of ``learning.py``; tuned with the run's IFDS margin,
``env.scenario.ifds_margin``, read from its actor file) on the same instances. Per run, set and
file: the paired difference of return per UAV against the constant per seed (95% interval over
instances), its mean over seeds (95% over seeds), collisions and success per seed. Prints a
table; writes ``--out`` with the commit.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from learning import RESULTS, _fly, _heldout_spec, _paired_seed, _reference_env, _tuned, ci95
from provenance import source_commit
from torchrl_ctfde.evaluation import load_actor_checkpoint

FILES = ("actor.pt", "actor_final.pt")


def _run_arg(text: str):
    label, sep, path = text.partition("=")
    if not sep or not label or not path:
        raise argparse.ArgumentTypeError(f"--runs takes LABEL=DIR, got {text!r}")
    return label, Path(path)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=_run_arg, nargs="+", required=True, help="LABEL=DIR, DIR holding seed_<s>/")
    p.add_argument("--eval-seeds", type=int, nargs="+", default=[10_000], help="first seed of each instance set")
    p.add_argument("--instances", type=int, default=100)
    p.add_argument("--max-steps", type=int, default=300)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", type=Path, default=RESULTS / "search_ablation.json")
    args = p.parse_args(argv)
    if args.instances < 1:
        p.error("--instances must be >= 1")
    for label, run in args.runs:
        if not sorted(run.glob("seed_*/actor.pt")):
            p.error(f"--runs {label}={run}: no seed_<s>/actor.pt there")
    torch.set_num_threads(args.threads)
    out = {"commit": source_commit(), "instances": args.instances, "max_steps": args.max_steps,
           "baselines": {}, "runs": {}}
    base = {}

    def baseline(margin: float, first: int):
        """The tuned constant's returns on the set from ``first``, planned with the runs' IFDS margin."""
        if (margin, first) not in base:
            spec = _heldout_spec(args.max_steps, margin)
            tuned = _tuned(RESULTS / "tuned_ifds", spec)
            got = _fly(_reference_env(spec, args.instances), tuned, list(range(first, first + args.instances)))
            base[margin, first] = got["return"]
            out["baselines"].setdefault(f"{margin:g}", {"tuned_action": tuned.action.tolist(), "sets": {}})["sets"][
                str(first)] = {"tuned_return": ci95(got["return"]), "tuned_collisions": float(got["collisions"].mean())}
        return base[margin, first]

    rows = []
    for label, run in args.runs:
        out["runs"][label] = {"dir": str(run), "sets": {}}
        seed_dirs = sorted(run.glob("seed_*"), key=lambda d: int(d.name.split("_")[1]))
        margin = load_actor_checkpoint(seed_dirs[0] / "actor.pt").spec.scenario.ifds_margin
        out["runs"][label]["ifds_margin"] = margin
        for first in args.eval_seeds:
            tuned_return = baseline(margin, first)
            seeds = list(range(first, first + args.instances))
            cell = {}
            for name in FILES:
                per_seed = []
                for d in seed_dirs:
                    per_seed.append({"seed": int(d.name.split("_")[1]),
                                     **_paired_seed(load_actor_checkpoint(d / name, name=name),
                                                    _heldout_spec(args.max_steps), seeds, tuned_return)})
                means = [s["paired_vs_tuned"]["mean"] for s in per_seed]
                cell[name] = {"per_seed": per_seed, "paired_vs_tuned": ci95(means),
                              "relative_vs_tuned": float(np.mean(means) / abs(tuned_return.mean())),
                              "collisions": ci95([s["collisions"] for s in per_seed])}
                rows.append((label, first, name, cell[name]))
            out["runs"][label]["sets"][str(first)] = cell
    print(f"{'run':>12} | {'set':>6} | {'file':>14} | per seed vs tuned | mean over seeds | Co. per seed")
    for label, first, name, c in rows:
        seeds = " ".join(f"{s['paired_vs_tuned']['mean']:+.2f}" for s in c["per_seed"])
        co = " ".join(f"{s['collisions']:.2f}" for s in c["per_seed"])
        m = c["paired_vs_tuned"]
        print(f"{label:>12} | {first:>6} | {name:>14} | {seeds} | {m['mean']:+.2f} ± {m['ci95']:.2f} "
              f"({100 * c['relative_vs_tuned']:+.1f}%) | {co}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
