"""The IFDS margin (``env.scenario.ifds_margin``): the reference planners, and trained actors, flown with several margins.

    python benchmarks/ifds_margin.py                      # tuned constant, fixed IFDS, lookahead
    python benchmarks/ifds_margin.py --runs cem=benchmarks/results/learning/cem_log16m_p32/ctfde_mpc

For every ``--margins`` value ``m`` and every instance set (``--eval-seeds`` starts, U6/V15,
``--instances`` each; 10,000 is ``learning.py``'s held-out set): the constant tuned with margin
``m`` (the cache of ``learning.py``, tuned when missing), the fixed IFDS (box mid-point) and the
privileged lookahead, all planning with margin ``m``: success, return per UAV and contacts per
instance; and the tuned constant's score on its 32 tuning instances (seeds 20,000-20,031), by
which a user tuning the margin beside the constant picks it (the best is starred). Each
``--runs LABEL=DIR`` (``DIR/seed_<s>/actor.pt``) flies the same instances with its planner's
margin replaced by ``m`` (``scenario_overrides``), paired per instance against the constant tuned
at ``m``. Prints a table; writes ``--out`` with the commit.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from learning import RESULTS, _fly, _heldout_spec, _paired_seed, _reference_env, _tuned, ci95
from provenance import source_commit
from search_ablation import _run_arg
from torchrl_ctfde.envs import ScenarioConfig
from torchrl_ctfde.evaluation import load_actor_checkpoint
from torchrl_ctfde.planners import FixedIFDSPolicy, LookaheadIFDSPolicy


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--margins", type=float, nargs="+", default=[0.0, 0.05, 0.1, 0.15, 0.2])
    p.add_argument("--eval-seeds", type=int, nargs="+", default=[10_000, 30_000], help="first seed of each instance set")
    p.add_argument("--instances", type=int, default=100)
    p.add_argument("--max-steps", type=int, default=300)
    p.add_argument("--runs", type=_run_arg, nargs="*", default=[], help="LABEL=DIR, DIR holding seed_<s>/actor.pt")
    p.add_argument("--no-lookahead", action="store_true", help="skip the lookahead (the slowest reference)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", type=Path, default=RESULTS / "ifds_margin.json")
    args = p.parse_args(argv)
    if args.instances < 1:
        p.error("--instances must be >= 1")
    for m in args.margins:
        try:
            ScenarioConfig(ifds_margin=m)
        except ValueError as err:
            p.error(f"--margins: {err}")
    for label, run in args.runs:
        if not sorted(run.glob("seed_*/actor.pt")):
            p.error(f"--runs {label}={run}: no seed_<s>/actor.pt there")
    torch.set_num_threads(args.threads)
    actors = {label: [(int(d.parent.name.split("_")[1]), load_actor_checkpoint(d, name=label))
                      for d in sorted(run.glob("seed_*/actor.pt"), key=lambda d: int(d.parent.name.split("_")[1]))]
              for label, run in args.runs}
    out = {"commit": source_commit(), "instances": args.instances, "max_steps": args.max_steps,
           "runs": {label: str(run) for label, run in args.runs}, "margins": {}}
    lines = []
    for m in args.margins:
        spec = _heldout_spec(args.max_steps, m)
        scene = spec.scenario
        tuned = _tuned(RESULTS / "tuned_ifds", spec)
        refs = {"tuned": tuned, "fixed": FixedIFDSPolicy()}
        if not args.no_lookahead:
            refs["lookahead"] = LookaheadIFDSPolicy(scene, mode="ctfde")
        tuning_score = float(np.max(tuned.scores["score"]))
        cell = out["margins"][f"{m:g}"] = {"tuned_action": tuned.action.tolist(), "tuning_score": tuning_score, "sets": {}}
        for first in args.eval_seeds:
            seeds = list(range(first, first + args.instances))
            env = _reference_env(spec, len(seeds))
            row = {}
            for name, policy in refs.items():
                got = _fly(env, policy, seeds)
                row[name] = {"return": ci95(got["return"]), "success": float(got["success"].mean()),
                             "collisions": float(got["collisions"].mean()), "per_instance_return": got["return"].tolist()}
            base = np.asarray(row["tuned"]["per_instance_return"])
            for label, seeded in actors.items():
                per_seed = [{"seed": seed, **_paired_seed(method, _heldout_spec(args.max_steps), seeds, base,
                                                          scenario_overrides={"ifds_margin": m})}
                            for seed, method in seeded]
                row[label] = {"per_seed": per_seed, "paired_vs_tuned": ci95([s["paired_vs_tuned"]["mean"] for s in per_seed]),
                              "collisions": ci95([s["collisions"] for s in per_seed])}
            for name in refs:
                row[name].pop("per_instance_return")
            cell["sets"][str(first)] = row
            lines.append((m, first, row))
    best = max(out["margins"], key=lambda k: out["margins"][k]["tuning_score"])
    out["best_margin_on_tuning_instances"] = float(best)
    print("tuned constant on its tuning instances: " + ", ".join(
        f"margin {k}{'*' if k == best else ''} {v['tuning_score']:.2f} {np.round(v['tuned_action'], 3).tolist()}"
        for k, v in out["margins"].items()))
    print(f"{'margin':>6} | {'set':>6} | tuned return (Co.) | fixed (Co.) | lookahead (Co.) | runs: vs tuned per seed (Co. per seed)")
    for m, first, row in lines:
        refs_txt = " | ".join(f"{row[n]['return']['mean']:.2f} ({row[n]['collisions']:.2f})" if n in row else "-"
                              for n in ("tuned", "fixed", "lookahead"))
        runs_txt = "; ".join(f"{label}: " + " ".join(f"{s['paired_vs_tuned']['mean']:+.2f}" for s in row[label]["per_seed"])
                             + " (" + " ".join(f"{s['collisions']:.2f}" for s in row[label]["per_seed"]) + ")"
                             for label in actors)
        print(f"{m:>6g} | {first:>6} | {refs_txt} | {runs_txt}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2))
    _plot(out, list(actors), args.eval_seeds, args.out.with_suffix(".png"))
    print(f"wrote {args.out} and {args.out.with_suffix('.png')}")
    return 0


def _plot(out: dict, labels, sets, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    margins = sorted(out["margins"], key=float)
    x = [float(m) for m in margins]
    fig, axes = plt.subplots(2, len(sets), figsize=(4.2 * len(sets), 6), squeeze=False, sharex=True)
    for j, first in enumerate(sets):
        rows = [out["margins"][m]["sets"][str(first)] for m in margins]
        for name, style in (("tuned", "o-"), ("fixed", "s:"), ("lookahead", "^--")):
            if name in rows[0]:
                axes[0, j].plot(x, [r[name]["return"]["mean"] for r in rows], style, label=name)
                axes[1, j].plot(x, [r[name]["collisions"] for r in rows], style, label=name)
        for label in labels:
            tuned = np.array([r["tuned"]["return"]["mean"] for r in rows])
            gain = np.array([r[label]["paired_vs_tuned"]["mean"] for r in rows])
            half = np.array([r[label]["paired_vs_tuned"]["ci95"] for r in rows])
            axes[0, j].errorbar(x, tuned + gain, yerr=half, fmt="d-", capsize=3, label=f"{label} (mean of seeds)")
            axes[1, j].plot(x, [r[label]["collisions"]["mean"] for r in rows], "d-", label=label)
        axes[0, j].set_title(f"{out['instances']} U6/V15 instances from seed {first}", fontsize=9)
        axes[1, j].set_xlabel("env.scenario.ifds_margin (m)")
    axes[0, 0].set_ylabel("return per UAV")
    axes[1, 0].set_ylabel("contacts per instance")
    axes[0, 0].legend(fontsize=7)
    fig.suptitle(f"IFDS margin, commit {out['commit']}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
