"""Cost of MeanFieldTransform per call, beside one UAVPathfindingEnv step.

    python benchmarks/mean_field.py [--repeats 40] [--rounds 4] [--device cpu] [--out benchmarks/results/mean_field.json]

Sizes: 4096 envs x 8 agents, and 1 env x 8, 128 and 1024 agents, for both weightings, with and
without a radius (the extended observation of ``MeanFieldSpec.transform``: MeanFieldTransform +
CatTensors, the CTFDE wiring). The reference is one step of an 8-UAV ``UAVPathfindingEnv`` at
4096 envs, measured in the same run (bare, in a ``TransformedEnv`` without transform, and with
the extended observation); the target is a transform cost of at most 20% of that step.

Every timed call runs in several interleaved rounds, so a burst of load from other processes
spreads over all of them and the ratios stay meaningful; medians and minima of all calls are
reported, after a warm-up, with ``torch.set_num_threads(2)``.
"""
from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv

from provenance import source_commit
from torchrl_ctfde.envs import UAVPathfindingEnv
from torchrl_ctfde.policy_spec import MeanFieldSpec

SIZES = [(4096, 8), (1, 8), (1, 128), (1, 1024)]
VARIANTS = [("inverse_distance", None), ("inverse_distance", 2.0), ("uniform", None), ("uniform", 2.0)]
ENV_SIZE = (4096, 8)
TARGET = 0.20


def interleaved(calls, device, repeats, warmup, rounds):
    """(median, min) seconds of each call, timed in ``rounds`` interleaved passes."""
    def sync():
        if device.type == "cuda":
            torch.cuda.synchronize(device)

    times = [[] for _ in calls]
    for fn in calls:
        for _ in range(warmup):
            fn()
    for _ in range(rounds):
        for fn, acc in zip(calls, times):
            fn()  # re-warm after the other calls
            sync()
            for _ in range(max(1, repeats // rounds)):
                t0 = time.perf_counter()
                fn()
                sync()
                acc.append(time.perf_counter() - t0)
    return [(statistics.median(acc), min(acc)) for acc in times]


def _fresh(obs, pos, num_envs, n_agents):
    # a new tensordict around the same tensors for every call: the transform overwrites the observation
    return TensorDict({"agents": TensorDict({"observation": obs, "position": pos}, [num_envs, n_agents])}, [num_envs])


def env_calls(num_envs, n_uavs, device):
    """Step closures (always from the same state) of the base env, a bare TransformedEnv and the transformed env."""
    def make():
        return UAVPathfindingEnv(num_envs=num_envs, n_uavs=n_uavs, n_targets=4, mode="ctfde", seed=0, device=device)

    base = make()
    envs = {"base": base, "wrapped": TransformedEnv(make()),
            "transformed": TransformedEnv(make(), MeanFieldSpec(normalize_count=True).transform())}
    action = base.rand_action(base.reset()).get(("agents", "action")).clone()
    calls = {}
    for name, env in envs.items():
        data = env.reset().set(("agents", "action"), action.clone())
        calls[name] = functools.partial(lambda e, d: e.step(d.clone()), env, data)
    return calls, base.observation_spec["agents", "observation"].shape[-1]


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=40, help="timed calls per row")
    parser.add_argument("--rounds", type=int, default=4, help="interleaved rounds")
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--out", default=str(Path(__file__).parent / "results" / "mean_field.json"))
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    load_before = os.getloadavg()
    steps, obs_dim = env_calls(*ENV_SIZE, device)

    rows, calls, harness = [], [], {}
    for num_envs, n_agents in SIZES:
        g = torch.Generator().manual_seed(0)
        # positions spread over a 10 m cube, so that radius 2 gives sparse neighbourhoods
        pos = (torch.rand(num_envs, n_agents, 3, generator=g) * 10.0).to(device)
        obs = torch.randn(num_envs, n_agents, obs_dim, generator=g).to(device)
        fresh = harness[f"{num_envs}x{n_agents}"] = functools.partial(_fresh, obs, pos, num_envs, n_agents)
        for weighting, radius in VARIANTS:
            t = MeanFieldSpec(radius=radius, weighting=weighting, normalize_count=True).transform()
            rows.append(dict(num_envs=num_envs, n_agents=n_agents, obs_dim=obs_dim, weighting=weighting, radius=radius))
            calls.append(functools.partial(lambda t, f: t._call(f()), t, fresh))  # what TransformedEnv.step runs
    timings = interleaved(calls + list(steps.values()) + list(harness.values()), device, args.repeats, args.warmup,
                          args.rounds)
    step_t = dict(zip(steps, timings[len(rows):len(rows) + len(steps)]))
    harness_t = {k: m for k, (m, _) in zip(harness, timings[len(rows) + len(steps):])}
    (base_med, base_min) = step_t["base"]
    for row, (med, best) in zip(rows, timings):
        at_size = (row["num_envs"], row["n_agents"]) == ENV_SIZE
        row.update(median_s=med, min_s=best, fraction_of_env_step=med / base_med if at_size else None,
                   fraction_of_env_step_min=best / base_min if at_size else None)
    at_size = [r for r in rows if r["fraction_of_env_step"] is not None]
    worst = max(r["fraction_of_env_step"] for r in at_size)
    worst_min = max(r["fraction_of_env_step_min"] for r in at_size)  # minima: robust to other processes' load
    env_result = dict(num_envs=ENV_SIZE[0], n_uavs=ENV_SIZE[1], obs_dim=obs_dim,
                      **{f"{k}_step_s": v[0] for k, v in step_t.items()},
                      **{f"{k}_step_min_s": v[1] for k, v in step_t.items()},
                      overhead_vs_base=step_t["transformed"][0] / base_med - 1.0,
                      overhead_vs_wrapper=step_t["transformed"][0] / step_t["wrapped"][0] - 1.0)

    print(f"torch {torch.__version__}, {args.threads} threads, device {device}, obs_dim {obs_dim}, "
          f"load average {load_before[0]:.2f} -> {os.getloadavg()[0]:.2f}")
    print(f"{'envs':>5} {'agents':>6} {'weighting':>16} {'radius':>6} {'median ms':>10} {'min ms':>8} {'% of step (med / min)':>22}")
    for r in rows:
        frac = (f"{100 * r['fraction_of_env_step']:9.2f}% / {100 * r['fraction_of_env_step_min']:6.2f}%"
                if r["fraction_of_env_step"] is not None else "")
        print(f"{r['num_envs']:>5} {r['n_agents']:>6} {r['weighting']:>16} {str(r['radius']):>6} "
              f"{1e3 * r['median_s']:>10.3f} {1e3 * r['min_s']:>8.3f} {frac:>22}")
    print(f"\nUAVPathfindingEnv.step, {ENV_SIZE[0]} envs x {ENV_SIZE[1]} UAVs (median / min): base {1e3 * base_med:.2f} / "
          f"{1e3 * base_min:.2f} ms, TransformedEnv without transform {1e3 * step_t['wrapped'][0]:.2f} ms, with the "
          f"extended observation {1e3 * step_t['transformed'][0]:.2f} ms ({100 * env_result['overhead_vs_base']:+.2f}%)")
    print(f"worst transform call at {ENV_SIZE[0]}x{ENV_SIZE[1]} = {100 * worst:.2f}% of a step by medians, "
          f"{100 * worst_min:.2f}% by minima (target <= {100 * TARGET:.0f}%); building the input tensordict: "
          + ", ".join(f"{k}: {1e3 * v:.3f} ms" for k, v in harness_t.items()))
    result = dict(benchmark="MeanFieldTransform", command=" ".join(["python", *sys.argv]), commit=source_commit(),
                  torch=torch.__version__, threads=args.threads, device=str(device),
                  cpu=platform.processor() or platform.machine(), cpu_count=os.cpu_count(),
                  load_average_before=list(load_before), load_average_after=list(os.getloadavg()),
                  repeats=args.repeats, rounds=args.rounds, warmup=args.warmup, transform=rows, harness_s=harness_t,
                  env_step=env_result, target_fraction=TARGET, target_met=worst <= TARGET,
                  target_met_by_minima=worst_min <= TARGET, timestamp=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    print(f"wrote {out}")
    return result


if __name__ == "__main__":
    main()
