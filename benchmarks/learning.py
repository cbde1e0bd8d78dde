"""Learning benchmark: the variants over several seeds against the tuned constant, and the held-out results table.

    python benchmarks/learning.py                                  # 4 variants x 5 seeds, 48,000 steps each
    python benchmarks/learning.py --variants ctfde_mpc --seeds 0 1 --frames 24000   # quicker
    python benchmarks/learning.py --references-only --eval-seed 10000 30000        # results/heldout.md

Training (the default): each run is ``torchrl_ctfde.training.train`` (``experiment=default``: U6,
V15) for ``--frames`` env steps, validated on ``logger.eval_instances`` instances, which pick its
``actor.pt``; runs live in (and resume from) ``--out/<variant>/seed_<s>/``. Every run's
``actor.pt`` and ``actor_final.pt`` then fly ``--instances`` held-out instances from
``--eval-seed``, paired per instance against the tuned constant, beside the references (tuned,
fixed IFDS, ORCA-3D, the lookahead). Writes ``learning.json`` (per variant mean and 95% interval
over seeds; per seed the paired difference, the tuned-to-lookahead gap closed, the actions'
spread, the median decision time of its actor and of the lookahead for one step of 64 envs),
``learning_curves.png`` and, with a world model, ``fig6.png`` (L_lambda, L_mu, mean N).

``--sizes 12 24 48``: every run's ``actor.pt`` also flies ``--size-instances`` held-out instances
(``--size-steps`` long) at each size, paired against the constant tuned at that size, beside the
lookahead (``learning.json``'s ``sizes``).

``--references-only``: no training; the references and ``checkpoints/*.pt`` fly every
``--eval-seed`` set, each paired against the constant tuned with its own IFDS margin, beside the
five-seed rows of ``learning.json`` on the same instances; writes ``heldout.md`` and ``heldout.json``.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from provenance import source_commit
from table1 import LEARNED
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_ctfde.evaluation import (
    PolicyMethod, ci95, fly, heldout_spec, load_actor_checkpoint, paired_row, reset_instances, tuned_constant,
    tuned_constant_in)
from torchrl_ctfde.planners import FixedIFDSPolicy, LookaheadIFDSPolicy, ORCAPlanner
from torchrl_ctfde.training import load_train_config, train
from torchrl_ctfde.training.plots import read_scalars

RESULTS = Path(__file__).parent / "results"
CHECKPOINTS = Path(__file__).resolve().parents[1] / "checkpoints"
TUNED, LOOKAHEAD = "IFDS (tuned)", "IFDS (lookahead, onboard MPC)"


def references(spec, seeds, cache: Path) -> dict:
    """Per-instance metrics of the reference planners on ``seeds``, the IFDS ones planning with ``spec``'s scene."""
    policies = {TUNED: tuned_constant(cache, spec), "IFDS (fixed, box mid-point)": FixedIFDSPolicy(),
                LOOKAHEAD: LookaheadIFDSPolicy(spec.scenario, mode="ctfde")}
    out = {name: fly(PolicyMethod(p, name=name, mode="ctfde"), spec, seeds) for name, p in policies.items()}
    out["ORCA-3D"] = fly(ORCAPlanner(), spec, seeds)
    return out


def _band(curves):
    """Mean and 95% band of several ``(steps, values)`` curves, interpolated onto the span they share."""
    steps = curves[0][0]
    for c in curves[1:]:
        steps = np.intersect1d(steps, c[0])
    if steps.size < 2 and len(curves) > 1:  # a search's generations fly different numbers of env steps
        steps = np.linspace(max(c[0].min() for c in curves), min(c[0].max() for c in curves), 50)
    vals = np.stack([np.interp(steps, c[0], c[1]) for c in curves])
    half = np.array([ci95(col)["ci95"] for col in vals.T]) if len(curves) > 1 else np.zeros(len(steps))
    return steps, vals.mean(0), np.nan_to_num(half)


def _figures(args, out: Path, results: Path, cfg, spec, tuned) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.4))
    for variant in args.variants:
        steps, mean, half = _band([read_scalars(out / variant / f"seed_{s}")["eval/return"] for s in args.seeds])
        ax.plot(steps, mean, label=f"{variant}{args.label} ({len(args.seeds)} seeds)")
        ax.fill_between(steps, mean - half, mean + half, alpha=0.2)
    val = list(range(cfg.logger.eval_seed, cfg.logger.eval_seed + cfg.logger.eval_instances))  # the curves' instances
    lines = {"tuned IFDS": tuned, "fixed IFDS": FixedIFDSPolicy(), "lookahead IFDS": LookaheadIFDSPolicy(spec.scenario, mode="ctfde")}
    for (name, policy), style in zip(lines.items(), ("--", ":", (0, (1, 4)))):
        got = fly(PolicyMethod(policy, mode="ctfde"), spec, val)
        ax.axhline(float(got["return"].mean()), color="gray", linestyle=style, label=name)
    ax.set(xlabel="env steps", ylabel=f"return per UAV ({len(val)} validation U6/V15 instances)")
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(results / "learning_curves.png", dpi=110)
    plt.close(fig)
    keys = (("loss/world_model_observation", r"$L_\lambda$"), ("loss/world_model_reward", r"$L_\mu$"),
            ("train/horizon_mean", "mean prediction step N"))
    if "ctfde_mpc" not in args.variants or not all(keys[0][0] in read_scalars(out / "ctfde_mpc" / f"seed_{s}")
                                                   for s in args.seeds):
        return
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.4))
    for ax, (key, label) in zip(axes, keys):
        steps, mean, _ = _band([read_scalars(out / "ctfde_mpc" / f"seed_{s}")[key] for s in args.seeds])
        bins = np.floor((steps - 1) / (cfg.collector.frames_per_batch * args.eval_every))  # one point per interval
        ax.plot([steps[bins == b].max() for b in np.unique(bins)], [mean[bins == b].mean() for b in np.unique(bins)],
                marker="o", markersize=3)
        ax.set(xlabel="env steps", title=label)
    fig.suptitle(f"CTFDE-MPC world model, mean of {len(args.seeds)} seeds")
    fig.tight_layout()
    fig.savefig(results / "fig6.png", dpi=110)
    plt.close(fig)


def decision_ms(method, spec, seeds, repeats: int = 7) -> float:
    """Median ms of one decision of ``method`` for every UAV of ``len(seeds)`` envs at their first state (one thread)."""
    env = method.make_env(spec, num_envs=len(seeds))
    td = reset_instances(env, seeds)
    times = []
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(repeats + 1):  # the first call warms up
            start = time.perf_counter()
            method.policy(td.clone())
            times.append(1e3 * (time.perf_counter() - start))
    return float(np.median(times[1:]))


def other_sizes(args, out: Path, results: Path, cfg) -> dict:
    """Every run's ``actor.pt`` at the swarm sizes ``--sizes``, paired against the constant tuned at that size."""
    seeds = list(range(args.eval_seed[0], args.eval_seed[0] + args.size_instances))
    table = {}
    for n in args.sizes:
        spec = heldout_spec(args.size_steps, cfg.env.scenario.ifds_margin, n, cfg.env.change_interval)
        tuned = tuned_constant_in(results, spec, dict(args.tune_instances_at).get(n, 32))
        base = fly(PolicyMethod(tuned, mode="ctfde"), spec, seeds)
        look = fly(PolicyMethod(LookaheadIFDSPolicy(spec.scenario, mode="ctfde"), mode="ctfde"), spec, seeds)
        rows = {TUNED: paired_row(base, base["return"]), LOOKAHEAD: paired_row(look, base["return"])}
        gap = look["return"].mean() - base["return"].mean()
        for variant in args.variants:
            per_seed = []
            for seed in args.seeds:
                got = fly(load_actor_checkpoint(out / variant / f"seed_{seed}" / "actor.pt"), spec, seeds)
                per_seed.append({"seed": seed, **paired_row(got, base["return"]),
                                 "gap_closed": float((got["return"] - base["return"]).mean() / gap)})
                print(f"U{n} {variant} seed {seed}: {100 * per_seed[-1]['relative_vs_tuned']:+.1f}%, success "
                      f"{per_seed[-1]['success']:.2f}, Co {per_seed[-1]['collisions']:.2f}", flush=True)
            rows[variant] = {"per_seed": per_seed, **{k: ci95([r[k] for r in per_seed]) for k in
                                                      ("relative_vs_tuned", "success", "collisions", "gap_closed")}}
        table[f"U{n}"] = rows
    return table


def train_and_evaluate(args, out: Path, results: Path) -> dict:
    seeds = list(range(args.eval_seed[0], args.eval_seed[0] + args.instances))
    runs = {}
    for variant in args.variants:
        cfg = load_train_config(f"algo={variant}", f"collector.total_frames={args.frames}",
                                f"logger.eval_every={args.eval_every}", "logger.progress=true", *args.overrides)
        for seed in args.seeds:
            final = train(cfg, out / variant / f"seed_{seed}", seed=seed)
            runs[(variant, seed)] = {"wall_time": final["wall_time"], "frames": final["frames"]}
    spec = heldout_spec(cfg.env.max_steps, cfg.env.scenario.ifds_margin, cfg.env.n_uavs, cfg.env.change_interval)
    refs = references(spec, seeds, results / "tuned_ifds")
    base, ceiling = refs[TUNED]["return"], refs[LOOKAHEAD]["return"]
    per_seed, summary = {}, {}
    for variant in args.variants:
        rows = []
        for seed in args.seeds:
            run = out / variant / f"seed_{seed}"
            got = fly(load_actor_checkpoint(run / "actor.pt", name=variant), spec, seeds, record_actions=True)
            row = {"seed": seed, **paired_row(got, base), "steps": float(got["steps"].mean()),
                   "max_collisions": float(got["collisions"].max()), **runs[(variant, seed)]}
            row["gap_closed"] = float((got["return"] - base).mean() / (ceiling.mean() - base.mean()))
            timing = seeds[:64]  # one swarm step of 64 U6 envs, the actor against its teacher in the same run
            row["decision_ms"] = decision_ms(load_actor_checkpoint(run / "actor.pt"), spec, timing)
            row["lookahead_decision_ms"] = decision_ms(PolicyMethod(LookaheadIFDSPolicy(spec.scenario, mode="ctfde"),
                                                                    mode="ctfde"), spec, timing)
            # validation picks the best of many near-equal noisy scores: the last actor may be the better
            row["final"] = paired_row(fly(load_actor_checkpoint(run / "actor_final.pt"), spec, seeds), base)
            rows.append(row)
            print(f"{variant} seed {seed}: return {row['return']['mean']:.2f}, paired {row['paired_vs_tuned']['mean']:+.2f}"
                  f" ± {row['paired_vs_tuned']['ci95']:.2f} (final {row['final']['paired_vs_tuned']['mean']:+.2f}), "
                  f"success {row['success']:.2f}, Co {row['collisions']:.2f}, decision {row['decision_ms']:.1f} ms "
                  f"(lookahead {row['lookahead_decision_ms']:.1f} ms)", flush=True)
        per_seed[variant] = rows
        summary[variant] = {k: ci95([r[k]["mean"] if k == "return" else r[k] for r in rows])
                            for k in ("return", "success", "collisions", "relative_vs_tuned", "gap_closed", "wall_time",
                                      "decision_ms", "lookahead_decision_ms")}
    claims = {}
    if "ctfde" in args.variants and "ctfde_mpc" in args.variants:  # the paper: CTFDE's final return in half the steps
        target = summary["ctfde"]["return"]["mean"]
        reach = []
        for seed in args.seeds:
            steps, values = read_scalars(out / "ctfde_mpc" / f"seed_{seed}").get("eval/return", (np.array([]),) * 2)
            hit = np.nonzero(values >= target)[0]
            reach.append(float(steps[hit[0]]) if hit.size else float("nan"))
        claims.update(ctfde_final_return=target, ctfde_mpc_steps_to_ctfde_final_return=reach,
                      half_of_ctfde_steps=args.frames / 2)
    if "ctfde_mpc" in args.variants:  # mean N over the first and last tenth of training
        early, late = [], []
        for seed in args.seeds:
            steps, n = read_scalars(out / "ctfde_mpc" / f"seed_{seed}").get("train/horizon_mean", (np.array([]),) * 2)
            if n.size:
                span = steps.max() - steps.min()
                early.append(float(n[steps <= steps.min() + 0.1 * span].mean()))
                late.append(float(n[steps >= steps.max() - 0.1 * span].mean()))
        if early:
            claims["mean_horizon_first_tenth"], claims["mean_horizon_last_tenth"] = ci95(early), ci95(late)
    sizes = other_sizes(args, out, results, cfg) if args.sizes else {}
    _figures(args, out, results, cfg, spec, tuned_constant(results / "tuned_ifds", spec))
    ref_summary = {name: paired_row(r, base) for name, r in refs.items()}
    result = {"references": ref_summary, "variants": summary, "per_seed": per_seed, "claims": claims, "sizes": sizes}
    (results / "learning.json").write_text(json.dumps({"commit": source_commit(), "args": vars(args), **result}, indent=1))
    for name, m in {**ref_summary, **summary}.items():
        rel = m["relative_vs_tuned"]
        print(f"{name:>28} | return {m['return']['mean']:7.2f} ± {m['return']['ci95']:5.2f} | vs tuned "
              f"{100 * (rel['mean'] if isinstance(rel, dict) else rel):+.1f}%")
    print(json.dumps(claims, indent=1))
    return result


def heldout(args, results: Path) -> dict:
    """The references and the committed checkpoints on every ``--eval-seed`` set; ``heldout.md``."""
    cache = results / "tuned_ifds"
    learned = {name: load_actor_checkpoint(CHECKPOINTS / f"{stem}.pt", name=name) for name, stem in LEARNED.items()
               if (CHECKPOINTS / f"{stem}.pt").is_file()}
    margins = sorted({m.spec.scenario.ifds_margin for m in learned.values()} - {0.0})
    runs_file = results / "learning.json"
    runs = json.loads(runs_file.read_text()) if runs_file.is_file() else None
    label = {stem: name for name, stem in LEARNED.items()}
    sets = {}
    for first in args.eval_seed:
        seeds, spec = list(range(first, first + args.instances)), heldout_spec()
        refs = references(spec, seeds, cache)
        base = {0.0: refs[TUNED]["return"]}
        rows = {name: {**paired_row(got, base[0.0]), "against": TUNED} for name, got in refs.items()}
        for m in margins:
            name = f"IFDS (tuned, margin {m:g})"
            got = fly(PolicyMethod(tuned_constant(cache, heldout_spec(ifds_margin=m)), mode="ctfde"),
                      heldout_spec(ifds_margin=m), seeds)
            base[m] = got["return"]
            rows[name] = {**paired_row(got, base[0.0]), "against": TUNED}
        for name, method in learned.items():
            m = method.spec.scenario.ifds_margin
            rows[f"{name} (seed 0, checkpoints/{LEARNED[name]}.pt)"] = {
                **paired_row(fly(method, spec, seeds), base[m]), "against": f"IFDS (tuned, margin {m:g})" if m else TUNED}
        same = (runs is not None and runs["args"]["eval_seed"] in (first, [first]) and runs["args"]["instances"] == args.instances
                and abs(runs["references"].get("tuned IFDS", runs["references"].get(TUNED))["return"]["mean"]
                        - float(base[0.0].mean())) < 1e-3)
        for variant, s in (runs["variants"].items() if same else ()):
            rows[f"{label.get(variant, variant)} ({len(runs['per_seed'][variant])} seeds, learning.json at {runs['commit']})"] = {
                "return": s["return"], "success": s["success"]["mean"], "collisions": s["collisions"]["mean"],
                "paired_vs_tuned": ci95([r["paired_vs_tuned"]["mean"] for r in runs["per_seed"][variant]]),
                "relative_vs_tuned": s["relative_vs_tuned"]["mean"], "against": TUNED}
        sets[str(first)] = rows
    cmd = "python benchmarks/learning.py " + " ".join(sys.argv[1:])
    lines = [f"# Held-out results (U6/V15, {args.instances} instances per set)", "",
             f"Command: `{cmd.strip()}` at commit `{source_commit()}`. Return per UAV with its 95% interval over "
             "instances (over seeds for the multi-seed rows); the paired difference is taken instance by instance "
             "against the constant tuned with the same IFDS margin (\"against\"), a multi-seed row's interval over "
             "its seeds' paired means; Co. = contacts per instance.", ""]
    for first, rows in sets.items():
        lines += [f"## Seeds {first}-{int(first) + args.instances - 1}", "",
                  "| method | return per UAV | vs tuned constant (paired) | against | success | Co. |",
                  "|---|---:|---:|---|---:|---:|"]
        for name, r in rows.items():
            p = r["paired_vs_tuned"]
            vs = "–" if name == TUNED else f"{p['mean']:+.2f} ± {p['ci95']:.2f} ({100 * r['relative_vs_tuned']:+.1f}%)"
            lines.append(f"| {name} | {r['return']['mean']:.2f} ± {r['return']['ci95']:.2f} | {vs} | "
                         f"{'–' if name == TUNED else r['against']} | {r['success']:.2f} | {r['collisions']:.2f} |")
        lines.append("")
    (results / "heldout.md").write_text("\n".join(lines))
    (results / "heldout.json").write_text(json.dumps({"commit": source_commit(), "command": cmd, "sets": sets}, indent=1))
    print("\n".join(lines))
    return sets


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--variants", nargs="+", default=["ctpde", "ctfde", "ctfde_mpc", "dec_ddpg"])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("--frames", type=int, default=48_000)
    parser.add_argument("--instances", type=int, default=100, help="held-out instances per set")
    parser.add_argument("--eval-seed", type=int, nargs="+", default=[10_000],
                        help="first seed of each held-out set (training: one set)")
    parser.add_argument("--eval-every", type=int, default=2, help="iterations (1,600 env steps each) between evaluations")
    parser.add_argument("--sizes", type=int, nargs="*", default=[], help="also fly every run's actor at these swarm sizes")
    parser.add_argument("--size-instances", type=int, default=16, help="held-out instances per extra size")
    parser.add_argument("--size-steps", type=int, default=500, help="episode steps at the extra sizes")
    parser.add_argument("--tune-instances-at", type=int, nargs=2, action="append", default=[], metavar=("UAVS", "COUNT"),
                        help="tune the constant of one extra size on COUNT instances from seed 20,000 (default 32)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", default=str(RESULTS / "learning"), help="where the runs live")
    parser.add_argument("--results", default=str(RESULTS), help="where the JSON, tables and figures go")
    parser.add_argument("--label", default="", help="appended to the variants' names in the figure")
    parser.add_argument("--references-only", action="store_true",
                        help="no training: the references and checkpoints/*.pt on the held-out sets (heldout.md)")
    parser.add_argument("overrides", nargs="*", help="extra hydra overrides, e.g. optim.batch_size=256")
    args = parser.parse_args(argv)
    if args.frames < 1 or args.instances < 1:
        parser.error("--frames and --instances must be >= 1")
    if not args.references_only and len(args.eval_seed) != 1:
        parser.error("training evaluates on one held-out set: give one --eval-seed (or --references-only)")
    torch.set_num_threads(args.threads)
    results = Path(args.results)
    results.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    if args.references_only:
        heldout(args, results)
    else:
        train_and_evaluate(args, Path(args.out), results)
    print(f"{time.perf_counter() - started:.0f} s")


if __name__ == "__main__":
    main()
