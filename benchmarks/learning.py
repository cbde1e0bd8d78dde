"""Learning benchmark: the four variants over several seeds, against the non-learning bar and ceiling.

    python benchmarks/learning.py                                  # 4 variants x 5 seeds, 48,000 steps each
    python benchmarks/learning.py --variants ctfde_mpc --seeds 0 1 --frames 24000   # quicker
    python benchmarks/learning.py --variants ctfde_mpc --out results/learning_cem_rl \
        --results results/cem_rl --label " (CEM-RL)" search=cem     # the actor searched by CEM-RL

Every run is ``torchrl_ctfde.training.train`` with ``experiment=default`` settings (U6, V15) and
``--frames`` env steps, evaluated during training on ``logger.eval_instances`` validation
instances (seeds 40,000 on), which also select the actor it saves (``actor.pt``). Runs live in
``--out/<variant>/seed_<s>/`` and are resumed if present. At the end each run's actor flies the
``--instances`` held-out instances (seeds ``--eval-seed`` on, never seen in training,
batched, every env replaying its seeded instance), and so do, on the same instances:

* the tuned constant (:class:`~torchrl_ctfde.planners.TunedIFDSPolicy`, 5x5x5 grid on 32 tuning
  instances from seed 20,000; cached in ``results/tuned_ifds/``): the bar a learned policy must clear;
  it and the IFDS references below plan with the runs' ``env.scenario.ifds_margin``;
* the fixed IFDS (action-box mid-point), ORCA-3D, and the privileged
  :class:`~torchrl_ctfde.planners.LookaheadIFDSPolicy` (the ceiling).

Per variant: success, return per UAV and collisions (mean and 95% interval over seeds); per seed
the paired difference of return per UAV against the tuned constant, instance by instance, with its
95% interval, and the share of the tuned-to-lookahead gap closed; the spread of the actions on
held-out states (std of each component over the box width, share of actions within 0.01 of a
bound); the same return figures for the run's last actor (``actor_final.pt``, under ``final``).
Claims: env steps at which CTFDE-MPC first reaches CTFDE's final mean evaluation return
(the paper: at most half), and the mean prediction step N over the first and last tenth of
CTFDE-MPC's training. Writes ``results/learning.json``, ``results/learning_curves.png`` and
``results/fig6.png`` (L_lambda, L_mu and mean N per evaluation interval, as the paper's Fig. 6).
"""
from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from provenance import source_commit
from torchrl_ctfde.config import register_configs
from torchrl_ctfde.envs import ACTION_HIGH, ACTION_LOW, ScenarioConfig, UAVPathfindingEnv
from torchrl_ctfde.evaluation import (
    InstanceSpec,
    episode_summary,
    evaluate,
    load_actor_checkpoint,
    make_instances,
    reset_instances,
)
from torchrl_ctfde.planners import FixedIFDSPolicy, LookaheadIFDSPolicy, ORCAPlanner, TunedIFDSPolicy
from torchrl_ctfde.training import load_train_config, train
from torchrl_ctfde.training.plots import read_scalars

RESULTS = Path(__file__).parent / "results"
# two-sided 95% Student-t quantiles by degrees of freedom (a handful of seeds)
_T95 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262, 10: 2.228}


def ci95(values) -> dict:
    """Mean and half-width of the 95% Student-t interval of ``values``."""
    v = np.asarray(values, dtype=float)
    if v.size < 2:
        return {"mean": float(v.mean()), "ci95": float("nan"), "n": int(v.size)}
    t = _T95.get(v.size - 1, 1.96)
    return {"mean": float(v.mean()), "ci95": float(t * v.std(ddof=1) / math.sqrt(v.size)), "n": int(v.size)}


def _config(variant: str, frames: int, eval_every: int, overrides):
    return load_train_config(f"algo={variant}", f"collector.total_frames={frames}", f"logger.eval_every={eval_every}",
                             "logger.progress=true", *overrides)


def _fly(env, policy, seeds, record_actions=False):
    """Per-instance metrics (and the actions of UAVs still flying) of ``policy`` on ``seeds``."""
    actions = []

    def run(td):
        td = policy(td)
        if record_actions:
            flying = ~td.get(("agents", "info", "reached"))[..., 0]
            actions.append(td.get(("agents", "action"))[flying].detach().clone())
        return td

    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        out = episode_summary(env, run, tensordict=reset_instances(env, seeds))
    out = {k: v.cpu().numpy() for k, v in out.items()}
    if record_actions:
        a = torch.cat(actions)
        width = ACTION_HIGH - ACTION_LOW
        out["action_std"] = (a.std(0) / width).tolist()
        out["near_bound"] = float(((a - ACTION_LOW < 0.01) | (ACTION_HIGH - a < 0.01)).any(-1).float().mean())
        out["action_mean"] = a.mean(0).tolist()
    return out


def _reference_env(spec: InstanceSpec, num_envs: int) -> UAVPathfindingEnv:
    """The env the reference planners fly ``spec``'s instances in: CTFDE planning, the instance's scene."""
    return UAVPathfindingEnv(mode="ctfde", **{**spec.env_kwargs(), "num_envs": num_envs})


def _heldout_spec(max_steps: int, ifds_margin: float = 0.0, n_uavs: int = 6, change_interval: int = 15) -> InstanceSpec:
    """The scene of the held-out instances (default U6/V15), its IFDS planning with ``ifds_margin``."""
    return InstanceSpec(n_uavs=n_uavs, change_interval=change_interval, seed=0, max_steps=max_steps,
                        scenario=ScenarioConfig(ifds_margin=ifds_margin))


def _paired_seed(method, spec: InstanceSpec, seeds, base, **env_overrides) -> dict:
    """One trained actor on ``seeds`` in ``spec``'s scene (``env_overrides``: of its ``make_env``),
    its return paired per instance against ``base``; its collisions and success."""
    got = _fly(method.make_env(spec, num_envs=len(seeds), **env_overrides), method.policy, seeds)
    return {"paired_vs_tuned": ci95(got["return"] - base), "collisions": float(got["collisions"].mean()),
            "success": float(got["success"].mean())}


def _tuned(tuned_dir: Path, spec: InstanceSpec) -> TunedIFDSPolicy:
    """The constant tuned on 32 instances from seed 20,000 in ``spec``'s scene, cached in ``tuned_dir``.

    The cache is ``u<n>_v<V>_obstacle_t<max_steps>.json``, with ``_m<ifds_margin>`` appended when
    the scene's IFDS keeps a margin (the constant is tuned with the planner it flies).
    """
    margin = spec.scenario.ifds_margin
    name = f"u{spec.n_uavs}_v{spec.change_interval}_obstacle_t{spec.max_steps}" + (f"_m{margin:g}" if margin else "")
    return TunedIFDSPolicy.load_or_tune(tuned_dir / f"{name}.json", range(20000, 20032), n_uavs=spec.n_uavs,
                                        change_interval=spec.change_interval, max_steps=spec.max_steps,
                                        scenario=spec.scenario, progress=False)


def _band(curves):
    """Mean and 95% band of several ``(steps, values)`` curves on their common steps.

    Curves logged at different steps (a search's generations fly different numbers of env
    steps) are interpolated onto 50 points of the span they share.
    """
    steps = curves[0][0]
    for c in curves[1:]:
        steps = np.intersect1d(steps, c[0])
    if steps.size < 2 and len(curves) > 1:
        steps = np.linspace(max(c[0].min() for c in curves), min(c[0].max() for c in curves), 50)
    vals = np.stack([np.interp(steps, c[0], c[1]) for c in curves])
    half = np.array([ci95(col)["ci95"] for col in vals.T]) if len(curves) > 1 else np.zeros(len(steps))
    return steps, vals.mean(0), np.nan_to_num(half)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--variants", nargs="+", default=["ctpde", "ctfde", "ctfde_mpc", "dec_ddpg"])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("--frames", type=int, default=48_000)
    parser.add_argument("--instances", type=int, default=100, help="held-out instances of the final evaluation")
    parser.add_argument("--eval-seed", type=int, default=10_000)
    parser.add_argument("--eval-every", type=int, default=2, help="iterations (1,600 env steps each) between evaluations")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", default=str(RESULTS / "learning"), help="where the runs live")
    parser.add_argument("--results", default=str(RESULTS), help="where learning.json and the figures go")
    parser.add_argument("--label", default="", help="appended to the variants' names in the figure, e.g. ' (CEM-RL)'")
    parser.add_argument("overrides", nargs="*", help="extra hydra overrides, e.g. optim.batch_size=256 or search=cem")
    args = parser.parse_args(argv)
    if args.frames < 1 or args.instances < 1:
        parser.error("--frames and --instances must be >= 1")
    torch.set_num_threads(args.threads)
    register_configs()
    out, results = Path(args.out), Path(args.results)
    results.mkdir(parents=True, exist_ok=True)
    seeds = list(range(args.eval_seed, args.eval_seed + args.instances))
    started = time.perf_counter()

    runs = {}
    for variant in args.variants:
        cfg = _config(variant, args.frames, args.eval_every, args.overrides)
        for seed in args.seeds:
            final = train(cfg, out / variant / f"seed_{seed}", seed=seed)
            runs[(variant, seed)] = {"wall_time": final["wall_time"], "frames": final["frames"]}
    env_cfg = cfg.env

    # the reference methods on the held-out instances, planning with the runs' IFDS margin in the default scene
    spec = _heldout_spec(env_cfg.max_steps, env_cfg.scenario.ifds_margin, env_cfg.n_uavs, env_cfg.change_interval)
    scene = spec.scenario
    ref_env = _reference_env(spec, len(seeds))
    tuned = _tuned(results / "tuned_ifds", spec)
    refs = {
        "tuned IFDS": _fly(ref_env, tuned, seeds),
        "fixed IFDS": _fly(ref_env, FixedIFDSPolicy(), seeds),
        "lookahead IFDS": _fly(ref_env, LookaheadIFDSPolicy(scene, mode="ctfde"), seeds),
    }
    orca = evaluate(ORCAPlanner(), make_instances(len(seeds), n_uavs=spec.n_uavs, change_interval=spec.change_interval,
                                                  base_seed=args.eval_seed, max_steps=spec.max_steps, scenario=scene),
                    progress=False)
    refs["ORCA-3D"] = {k: np.array([r[k] for r in orca]) for k in ("return", "success", "collisions", "steps")}
    ref_summary = {name: {k: ci95(r[k]) for k in ("return", "success", "collisions", "steps")} for name, r in refs.items()}
    base, ceiling = refs["tuned IFDS"]["return"], refs["lookahead IFDS"]["return"]

    per_seed, summary = {}, {}
    for variant in args.variants:
        rows = []
        for seed in args.seeds:
            run = out / variant / f"seed_{seed}"
            method = load_actor_checkpoint(run / "actor.pt", name=variant)
            env = method.make_env(spec, num_envs=len(seeds))
            got = _fly(env, method.policy, seeds, record_actions=True)
            diff = got["return"] - base
            row = {
                "seed": seed, **{k: float(got[k].mean()) for k in ("return", "success", "collisions", "steps")},
                "max_collisions": float(got["collisions"].max()),
                "paired_vs_tuned": ci95(diff), "relative_vs_tuned": float(diff.mean() / abs(base.mean())),
                "gap_closed": float(diff.mean() / (ceiling.mean() - base.mean())),
                "action_std": got["action_std"], "near_bound": got["near_bound"], "action_mean": got["action_mean"],
                **runs[(variant, seed)],
            }
            # the run's last actor beside the selected one: validation picks the best of many
            # near-equal noisy scores, so the selected actor can be the luckier, not the better
            last = load_actor_checkpoint(run / "actor_final.pt", name=variant)
            got_last = _fly(last.make_env(spec, num_envs=len(seeds)), last.policy, seeds)
            diff_last = got_last["return"] - base
            row["final"] = {**{k: float(got_last[k].mean()) for k in ("return", "success", "collisions")},
                            "paired_vs_tuned": ci95(diff_last),
                            "relative_vs_tuned": float(diff_last.mean() / abs(base.mean()))}
            rows.append(row)
            print(f"{variant} seed {seed}: return {row['return']:.2f} (tuned {base.mean():.2f}, paired "
                  f"{row['paired_vs_tuned']['mean']:+.2f} ± {row['paired_vs_tuned']['ci95']:.2f}), success "
                  f"{row['success']:.2f}, Co {row['collisions']:.2f}, action std {np.round(row['action_std'], 3)}, "
                  f"near bound {row['near_bound']:.2f}; actor_final.pt paired "
                  f"{row['final']['paired_vs_tuned']['mean']:+.2f} ± {row['final']['paired_vs_tuned']['ci95']:.2f}, "
                  f"Co {row['final']['collisions']:.2f}", flush=True)
        per_seed[variant] = rows
        summary[variant] = {k: ci95([r[k] for r in rows]) for k in
                            ("return", "success", "collisions", "relative_vs_tuned", "gap_closed", "wall_time")}
        summary[variant]["final"] = {k: ci95([r["final"][k] for r in rows])
                                     for k in ("return", "success", "collisions", "relative_vs_tuned")}

    claims = {}
    if "ctfde" in args.variants and "ctfde_mpc" in args.variants:
        target = summary["ctfde"]["return"]["mean"]
        reach = []
        for seed in args.seeds:
            steps, values = read_scalars(out / "ctfde_mpc" / f"seed_{seed}").get("eval/return", (np.array([]),) * 2)
            hit = np.nonzero(values >= target)[0]
            reach.append(float(steps[hit[0]]) if hit.size else float("nan"))
        claims["ctfde_final_return"] = target
        claims["ctfde_mpc_steps_to_ctfde_final_return"] = reach
        claims["half_of_ctfde_steps"] = args.frames / 2
    if "ctfde_mpc" in args.variants:
        early, late = [], []
        for seed in args.seeds:
            steps, n = read_scalars(out / "ctfde_mpc" / f"seed_{seed}").get("train/horizon_mean", (np.array([]),) * 2)
            if n.size:
                span = steps.max() - steps.min()
                early.append(float(n[steps <= steps.min() + 0.1 * span].mean()))
                late.append(float(n[steps >= steps.max() - 0.1 * span].mean()))
        claims["mean_horizon_first_tenth"], claims["mean_horizon_last_tenth"] = ci95(early), ci95(late)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.4))
    for variant in args.variants:
        curves = [read_scalars(out / variant / f"seed_{s}")["eval/return"] for s in args.seeds]
        steps, mean, half = _band(curves)
        ax.plot(steps, mean, label=f"{variant}{args.label} ({len(args.seeds)} seeds)")
        ax.fill_between(steps, mean - half, mean + half, alpha=0.2)
    # the references on the curves' own instances: the validation instances of the training runs
    val = list(range(cfg.logger.eval_seed, cfg.logger.eval_seed + cfg.logger.eval_instances))
    val_env = _reference_env(spec, len(val))
    lines = {"tuned IFDS": tuned, "fixed IFDS": FixedIFDSPolicy(),
             "lookahead IFDS": LookaheadIFDSPolicy(scene, mode="ctfde")}
    for (name, policy), style in zip(lines.items(), ("--", ":", (0, (1, 4)))):
        ax.axhline(float(_fly(val_env, policy, val)["return"].mean()), color="gray", linestyle=style, label=name)
    ax.set_xlabel("env steps")
    ax.set_ylabel(f"return per UAV ({len(val)} validation U6/V15 instances)")
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(results / "learning_curves.png", dpi=110)
    plt.close(fig)

    has_model = all("loss/world_model_observation" in read_scalars(out / "ctfde_mpc" / f"seed_{s}")
                    for s in args.seeds) if "ctfde_mpc" in args.variants else False
    if has_model:  # not with search=cem: the plain search trains no world model
        fig, axes = plt.subplots(1, 3, figsize=(12, 3.4))
        for ax, (key, label) in zip(axes, (("loss/world_model_observation", r"$L_\lambda$"),
                                           ("loss/world_model_reward", r"$L_\mu$"),
                                           ("train/horizon_mean", "mean prediction step N"))):
            curves = [read_scalars(out / "ctfde_mpc" / f"seed_{s}")[key] for s in args.seeds]
            steps, mean, half = _band(curves)
            # one point per evaluation interval, as the paper's Fig. 6
            width = cfg.collector.frames_per_batch * args.eval_every
            bins = np.floor((steps - 1) / width)
            xs = np.array([steps[bins == b].max() for b in np.unique(bins)])
            ys = np.array([mean[bins == b].mean() for b in np.unique(bins)])
            ax.plot(xs, ys, marker="o", markersize=3)
            ax.set_xlabel("env steps")
            ax.set_title(label)
        fig.suptitle(f"CTFDE-MPC world model, mean of {len(args.seeds)} seeds")
        fig.tight_layout()
        fig.savefig(results / "fig6.png", dpi=110)
        plt.close(fig)

    result = {
        "commit": source_commit(), "args": vars(args), "seconds": time.perf_counter() - started,
        "references": ref_summary, "variants": summary, "per_seed": per_seed, "claims": claims,
    }
    (results / "learning.json").write_text(json.dumps(result, indent=1))
    print(f"\n{'method':>15} | {'success':>13} | {'return/UAV':>16} | {'Co.':>11} | vs tuned (paired, relative)")
    for name, r in ref_summary.items():
        print(f"{name:>15} | {r['success']['mean']:6.3f}        | {r['return']['mean']:7.2f} ± {r['return']['ci95']:5.2f} |"
              f" {r['collisions']['mean']:5.2f}       |")
    for variant, m in summary.items():
        print(f"{variant:>15} | {m['success']['mean']:6.3f} ± {m['success']['ci95']:4.3f} | "
              f"{m['return']['mean']:7.2f} ± {m['return']['ci95']:5.2f} | {m['collisions']['mean']:5.2f} ± "
              f"{m['collisions']['ci95']:4.2f} | {100 * m['relative_vs_tuned']['mean']:+.1f}% ± "
              f"{100 * m['relative_vs_tuned']['ci95']:.1f}%, gap closed {m['gap_closed']['mean']:+.2f}")
    print(json.dumps(claims, indent=1))


if __name__ == "__main__":
    main()
