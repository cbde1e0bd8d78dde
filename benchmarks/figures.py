"""Fig. 3 (3-D trajectories of a six-UAV instance over time) and Fig. 7 (return against scale per V).

Fig. 3 flies one seeded six-UAV instance with each method (CTFDE when its checkpoint exists, else
fixed IFDS; RRT*, ACO, ORCA-3D; the IFDS residual search when its checkpoint exists) and draws it
with ``plot_trajectories_3d`` at three moments. Fig. 7 plots the mean return (Re.) of the
per-instance CSVs of ``table1.py`` and ``table2.py`` against the number of UAVs, a line per change
interval, a panel per method.

    python benchmarks/figures.py                 # both figures (run table1.py / table2.py first for Fig. 7)
    python benchmarks/figures.py --only fig3 --seed 1003 --interval 5
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import torch

from provenance import source_commit
from table1 import build_method
from torchrl_ctfde.evaluation import InstanceSpec, evaluate_instance, plot_trajectories_3d, read_csv
from torchrl_ctfde.planners import ACOPlanner, FixedIFDSPolicy, ORCAPlanner, RRTStarPlanner

RESULTS = Path(__file__).resolve().parent / "results"


def fig3(args) -> list[Path]:
    spec = InstanceSpec(n_uavs=6, change_interval=args.interval, seed=args.seed, max_steps=args.max_steps)
    ctfde = build_method("CTFDE", args)  # the tables' checkpoint of that row, or None
    first = ("CTFDE", ctfde) if ctfde is not None else ("IFDS (fixed)", FixedIFDSPolicy())
    searched = build_method("IFDS residual search", args)
    methods = [first, ("RRT*", RRTStarPlanner(seed=args.seed)), ("ACO", ACOPlanner(seed=args.seed)),
               ("ORCA-3D", ORCAPlanner())] + ([("IFDS residual search", searched)] if searched is not None else [])
    out = []
    for name, method in methods:
        row, rollout = evaluate_instance(method, spec, name=name, return_rollout=True)
        if rollout is None:
            print(f"fig3 {name}: failed ({row['error']})")
            continue
        slug = "_".join("".join(c if c.isalnum() else " " for c in name.lower().replace("*", " star")).split())
        title = (f"{name}, U6 V{args.interval}, seed {args.seed}: Re. {row['return_total']:.1f}, "
                 f"Co. {row['collisions']:.0f}, {row['steps']:.0f} steps, Ti. {row['time']:.2f} s")
        path = plot_trajectories_3d(rollout, args.out / f"fig3_{slug}.png", title=title)
        print(f"fig3 {name}: {path}")
        out.append(path)
    return out


def fig7(args) -> Path | None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for path in sorted(args.out.glob("table[12]*_instances.csv"))  # table2_large_*: the big swarms' run
            for r in read_csv(path) if not r.get("error")]
    if not rows:
        print("fig7: no table1/table2 instance CSVs under", args.out, "- run benchmarks/table1.py and table2.py first")
        return None
    cells: dict = {}
    for r in rows:
        v = float(r["return_total"])
        if not math.isnan(v):
            cells.setdefault((r["method"], int(r["V"]), int(r["n_uavs"])), []).append(v)
    # a method with one swarm size has no curve (CTPDE: not in Table II, as in the paper)
    methods = sorted(m for m in {k[0] for k in cells} if len({k[2] for k in cells if k[0] == m}) > 1)
    cols, nrows = min(3, len(methods)), math.ceil(len(methods) / min(3, len(methods)))
    fig, axes = plt.subplots(nrows, cols, figsize=(5 * cols, 3.8 * nrows), squeeze=False)
    for ax, m in zip(axes.flat, methods):
        for V in sorted({k[1] for k in cells if k[0] == m}, reverse=True):
            sizes = sorted(k[2] for k in cells if k[0] == m and k[1] == V)
            means = [sum(cells[(m, V, u)]) / len(cells[(m, V, u)]) for u in sizes]
            ax.plot(sizes, means, marker="o", label=f"V{V}")
        ax.set(title=m, xlabel="number of UAVs", ylabel="episode return (Re.)", xscale="log")
        ax.xaxis.set_minor_locator(matplotlib.ticker.NullLocator())
        ax.set_xticks(sorted({k[2] for k in cells}))
        ax.xaxis.set_major_formatter(matplotlib.ticker.ScalarFormatter())
        ax.legend(fontsize=8)
    for ax in list(axes.flat)[len(methods):]:
        ax.set_visible(False)
    fig.suptitle("Fig. 7: return against scale (mean over instances)")
    fig.tight_layout()
    path = args.out / "fig7.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    print("fig7:", path)
    return path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--only", choices=["fig3", "fig7"], default=None)
    p.add_argument("--seed", type=int, default=1000, help="Fig. 3 instance seed")
    p.add_argument("--interval", type=int, default=15, help="Fig. 3 change interval V")
    p.add_argument("--max-steps", type=int, default=500)
    p.add_argument("--checkpoint-dir", type=Path, default=Path(__file__).resolve().parents[1] / "checkpoints")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", type=Path, default=RESULTS)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    args.out.mkdir(parents=True, exist_ok=True)
    if args.only in (None, "fig3"):
        fig3(args)
    if args.only in (None, "fig7"):
        fig7(args)
    made = {"fig3": "fig3_*.png", "fig7": "fig7.png"}
    cmd = "python benchmarks/figures.py " + " ".join(argv if argv is not None else sys.argv[1:])
    lines = [f"- `{made[k]}`: `{cmd.strip()}` at commit `{source_commit()}`" for k in made if args.only in (None, k)]
    record = args.out / "figures.md"
    old = [x for x in (record.read_text().splitlines() if record.is_file() else []) if x.startswith("- ")]
    kept = [x for x in old if not any(x.startswith(f"- `{made[k]}`") for k in made if args.only in (None, k))]
    record.write_text("# Where the figures come from\n\n" + "\n".join(kept + lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
