"""Learning benchmark: the four variants, several seeds, one env-step budget, the same held-out instances.

    python benchmarks/learning.py                                  # 4 variants x 3 seeds, 48,000 steps (about 35 min)
    python benchmarks/learning.py --variants ctfde ctfde_mpc --seeds 0 --frames 48000   # quicker

Every run is ``torchrl_ctfde.training.train`` with ``experiment=default`` settings (U6, V15) and
``--frames`` env steps, evaluated every ``--eval-every`` iterations on the same ``--instances``
held-out instances (deterministic policy), next to the fixed-parameter IFDS planner (the untrained
action-box mid-point) on those instances. Runs live in ``benchmarks/results/learning/<variant>/
seed_<s>/`` and are resumed if present. Writes ``benchmarks/results/learning.json`` and
``benchmarks/results/learning_curves.png`` and prints the table of ``benchmarks/README.md``:

* final evaluation success, return and collisions per variant (mean +- std over seeds);
* env steps at which CTFDE-MPC first reaches CTFDE's final mean evaluation return (the paper's
  claim: at most half of CTFDE's steps);
* wall time until the CTFDE-MPC runs first reach 90% evaluation success.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from torchrl_ctfde.config import register_configs
from torchrl_ctfde.training import train
from torchrl_ctfde.training.plots import read_scalars

ROOT = Path(__file__).resolve().parents[1]
RESULTS = Path(__file__).parent / "results"


def _config(variant: str, frames: int, instances: int, eval_every: int, overrides):
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose(
            "ctfde_mpc",
            overrides=[
                f"algo={variant}",
                f"collector.total_frames={frames}",
                f"logger.eval_instances={instances}",
                f"logger.eval_every={eval_every}",
                "logger.progress=true",
                *overrides,
            ],
        )
    return OmegaConf.to_object(cfg)


def _curve(run_dir: Path, key: str):
    s = read_scalars(run_dir)
    return s.get(key, (np.array([]), np.array([])))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--variants", nargs="+", default=["ctpde", "ctfde", "ctfde_mpc", "dec_ddpg"])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--frames", type=int, default=48_000)
    parser.add_argument("--instances", type=int, default=100)
    parser.add_argument("--eval-every", type=int, default=2, help="iterations (1,600 env steps each) between evaluations")
    parser.add_argument("--out", default=str(RESULTS / "learning"), help="where the runs live")
    parser.add_argument("--results", default=str(RESULTS),
                        help="where learning.json and learning_curves.png go")
    parser.add_argument("overrides", nargs="*", help="extra hydra overrides, e.g. env.change_interval=15")
    args = parser.parse_args(argv)
    if args.frames < 1 or args.instances < 1:
        parser.error("--frames and --instances must be >= 1")
    register_configs()
    out = Path(args.out)
    summary = {}
    for variant in args.variants:
        cfg = _config(variant, args.frames, args.instances, args.eval_every, args.overrides)
        finals = []
        for seed in args.seeds:
            finals.append(train(cfg, out / variant / f"seed_{seed}", seed=seed))
        summary[variant] = {
            k: {"mean": float(np.mean([f[k] for f in finals])), "std": float(np.std([f[k] for f in finals]))}
            for k in ("success", "return", "collisions", "frames", "wall_time")
        }
    # the fixed planner is scored in each variant's own env (CTPDE plans with every UAV, the rest locally)
    baselines = {
        variant: {
            k: float(_curve(out / variant / f"seed_{args.seeds[0]}", f"eval/fixed_ifds_{k}")[1][-1])
            for k in ("success", "return", "collisions")
        }
        for variant in args.variants
    }

    claims = {}
    if "ctfde" in summary and "ctfde_mpc" in summary:
        target = summary["ctfde"]["return"]["mean"]
        reach = []
        for seed in args.seeds:
            steps, values = _curve(out / "ctfde_mpc" / f"seed_{seed}", "eval/return")
            hit = np.nonzero(values >= target)[0]
            reach.append(float(steps[hit[0]]) if hit.size else float("nan"))
        claims["ctfde_mpc_steps_to_ctfde_final_return"] = reach
        claims["ctfde_final_steps"] = args.frames
    if "ctfde_mpc" in summary:
        times = []
        for seed in args.seeds:
            run = out / "ctfde_mpc" / f"seed_{seed}"
            steps, success = _curve(run, "eval/success")
            wall_steps, wall = _curve(run, "time/wall")
            hit = np.nonzero(success >= 0.9)[0]
            times.append(float(np.interp(steps[hit[0]], wall_steps, wall)) if hit.size and wall.size else float("nan"))
        claims["ctfde_mpc_wall_s_to_90pct_success"] = times

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    for variant in args.variants:
        curves = [_curve(out / variant / f"seed_{s}", "eval/return") for s in args.seeds]
        steps = curves[0][0]
        for c in curves[1:]:
            steps = np.intersect1d(steps, c[0])
        vals = np.stack([np.interp(steps, c[0], c[1]) for c in curves])
        ax.plot(steps, vals.mean(0), label=variant)
        ax.fill_between(steps, vals.mean(0) - vals.std(0), vals.mean(0) + vals.std(0), alpha=0.2)
    for mode_variant, ls in (("ctpde", ":"), ("ctfde", "--")):
        if mode_variant in baselines:
            ax.axhline(baselines[mode_variant]["return"], color="gray", linestyle=ls,
                       label=f"fixed IFDS ({mode_variant} planning)")
    ax.set_xlabel("env steps")
    ax.set_ylabel(f"evaluation return ({args.instances} held-out U6/V15 instances)")
    ax.legend()
    fig.tight_layout()
    results = Path(args.results)
    results.mkdir(parents=True, exist_ok=True)
    fig.savefig(results / "learning_curves.png", dpi=110)

    result = {"args": vars(args), "variants": summary, "fixed_ifds": baselines, "claims": claims}
    (results / "learning.json").write_text(json.dumps(result, indent=2))
    print(f"{'variant':>10} | {'success':>13} | {'return':>15} | {'collisions':>13} | {'wall s':>7} | "
          "fixed IFDS in the same env: success / return / collisions")
    for variant, m in summary.items():
        b = baselines[variant]
        print(
            f"{variant:>10} | {m['success']['mean']:6.2f} ± {m['success']['std']:4.2f} | "
            f"{m['return']['mean']:7.2f} ± {m['return']['std']:5.2f} | "
            f"{m['collisions']['mean']:6.2f} ± {m['collisions']['std']:4.2f} | {m['wall_time']['mean']:7.0f} | "
            f"{b['success']:.2f} / {b['return']:.2f} / {b['collisions']:.2f}"
        )
    print(json.dumps(claims, indent=2))


if __name__ == "__main__":
    main()
