"""Cost of MeanFieldTransform per call, beside one UAVPathfindingEnv step.

Sizes: 4096 envs x 8 agents, and 1 env x 8, 128 and 1024 agents, for both
weightings, with and without a radius (the extended observation of
``MeanFieldSpec.transform``: MeanFieldTransform + CatTensors, the CTFDE wiring). The
reference is one step of an 8-UAV ``UAVPathfindingEnv`` at 4096 envs, measured
in the same run; the target is a transform cost of at most 20% of that step.

Every timed thing (the transform rows and the env steps) runs in several
interleaved rounds, so a burst of load from other processes on a shared machine
spreads over all of them and the ratios stay meaningful; medians and minima of
all calls are reported, after a warm-up, with ``torch.set_num_threads(2)``.

Usage::

    python benchmarks/mean_field.py [--repeats 40] [--rounds 4] [--device cpu] \
        [--out benchmarks/results/mean_field.json]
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

from torchrl_ctfde.policy_spec import MeanFieldSpec

SIZES = [(4096, 8), (1, 8), (1, 128), (1, 1024)]
VARIANTS = [
    ("inverse_distance", None),
    ("inverse_distance", 2.0),
    ("uniform", None),
    ("uniform", 2.0),
]
ENV_SIZE = (4096, 8)
TARGET = 0.20


def _sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def interleaved(calls, device, repeats, warmup, rounds):
    """(median, min) seconds of each call, timed in ``rounds`` interleaved passes."""
    per_round = max(1, repeats // rounds)
    times = [[] for _ in calls]
    for fn in calls:
        for _ in range(warmup):
            fn()
    for _ in range(rounds):
        for fn, acc in zip(calls, times):
            fn()  # re-warm after the other calls
            _sync(device)
            for _ in range(per_round):
                t0 = time.perf_counter()
                fn()
                _sync(device)
                acc.append(time.perf_counter() - t0)
    return [(statistics.median(acc), min(acc)) for acc in times]


def make_data(num_envs, n_agents, obs_dim, device, seed=0):
    g = torch.Generator().manual_seed(seed)
    # positions spread over a 10 m cube so that radius=2 gives sparse neighbourhoods
    pos = torch.rand(num_envs, n_agents, 3, generator=g) * 10.0
    obs = torch.randn(num_envs, n_agents, obs_dim, generator=g)
    return obs.to(device), pos.to(device)


def _wrap(obs, pos, num_envs, n_agents):
    # a new tensordict around the same raw tensors (no copy) for every call:
    # the extended observation overwrites the observation entry
    return TensorDict(
        {"agents": TensorDict({"observation": obs, "position": pos}, [num_envs, n_agents])},
        batch_size=[num_envs],
    )


def _call_fresh(transform, fresh):
    # _call is what TransformedEnv.step / reset run
    return transform._call(fresh())


def _step_from(env, data):
    # always from the same state: the cost of a step, not of an episode's end
    return env.step(data.clone())


def env_calls(num_envs, n_uavs, device):
    """Step closures for the base env, a bare TransformedEnv and the transformed env."""
    try:
        from torchrl.envs import TransformedEnv

        from torchrl_ctfde.envs import UAVPathfindingEnv
    except ImportError as err:  # the env may not exist yet
        print(f"UAVPathfindingEnv unavailable ({err}); env part skipped", file=sys.stderr)
        return None, None

    def make():
        return UAVPathfindingEnv(
            num_envs=num_envs, n_uavs=n_uavs, n_targets=4, mode="ctfde", seed=0, device=device
        )

    base = make()
    obs_dim = base.observation_spec["agents", "observation"].shape[-1]
    envs = {
        "base": base,
        # the wrapper alone, to tell its cost from the transform's
        "wrapped": TransformedEnv(make()),
        "transformed": TransformedEnv(make(), MeanFieldSpec(normalize_count=True).transform()),
    }
    action = base.rand_action(base.reset()).get(("agents", "action")).clone()
    calls = {}
    for name, env in envs.items():
        data = env.reset()
        data.set(("agents", "action"), action.clone())
        calls[name] = functools.partial(_step_from, env, data)
    return calls, obs_dim


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=40, help="timed calls per row")
    parser.add_argument("--rounds", type=int, default=4, help="interleaved rounds")
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument(
        "--out", default=str(Path(__file__).parent / "results" / "mean_field.json")
    )
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    load_before = os.getloadavg()

    steps, obs_dim = env_calls(*ENV_SIZE, device)
    obs_dim = obs_dim or 32

    rows, calls, harness = [], [], {}
    for num_envs, n_agents in SIZES:
        obs, pos = make_data(num_envs, n_agents, obs_dim, device)
        fresh = functools.partial(_wrap, obs, pos, num_envs, n_agents)
        harness[f"{num_envs}x{n_agents}"] = fresh
        for weighting, radius in VARIANTS:
            t = MeanFieldSpec(radius=radius, weighting=weighting, normalize_count=True).transform()
            rows.append(
                dict(
                    num_envs=num_envs,
                    n_agents=n_agents,
                    obs_dim=obs_dim,
                    weighting=weighting,
                    radius=radius,
                )
            )
            calls.append(functools.partial(_call_fresh, t, fresh))
    step_names = list(steps) if steps else []
    all_calls = calls + [steps[k] for k in step_names] + list(harness.values())
    timings = interleaved(all_calls, device, args.repeats, args.warmup, args.rounds)
    for row, (med, best) in zip(rows, timings):
        row.update(median_s=med, min_s=best)
    step_t = dict(zip(step_names, timings[len(rows) : len(rows) + len(step_names)]))
    harness_t = {k: m for k, (m, _) in zip(harness, timings[len(rows) + len(step_names) :])}

    env_result = None
    if steps:
        env_result = dict(
            num_envs=ENV_SIZE[0],
            n_uavs=ENV_SIZE[1],
            obs_dim=obs_dim,
            **{f"{k}_step_s": v[0] for k, v in step_t.items()},
            **{f"{k}_step_min_s": v[1] for k, v in step_t.items()},
        )
    base_med = step_t["base"][0] if steps else None
    base_min = step_t["base"][1] if steps else None
    for r in rows:
        at_env_size = (r["num_envs"], r["n_agents"]) == ENV_SIZE
        r["fraction_of_env_step"] = r["median_s"] / base_med if steps and at_env_size else None
        r["fraction_of_env_step_min"] = r["min_s"] / base_min if steps and at_env_size else None

    print(
        f"torch {torch.__version__}, {args.threads} threads, device {device}, obs_dim {obs_dim}, "
        f"load average {load_before[0]:.2f} -> {os.getloadavg()[0]:.2f}"
    )
    header = (
        f"{'envs':>5} {'agents':>6} {'weighting':>16} {'radius':>6} {'median ms':>10} "
        f"{'min ms':>8} {'% of step (med / min)':>22}"
    )
    print(header)
    print("-" * len(header))
    for r in rows:
        frac = (
            f"{100 * r['fraction_of_env_step']:9.2f}% / {100 * r['fraction_of_env_step_min']:6.2f}%"
            if r["fraction_of_env_step"] is not None
            else ""
        )
        print(
            f"{r['num_envs']:>5} {r['n_agents']:>6} {r['weighting']:>16} {str(r['radius']):>6} "
            f"{1e3 * r['median_s']:>10.3f} {1e3 * r['min_s']:>8.3f} {frac:>22}"
        )
    verdict = verdict_min = None
    if steps:
        at_size = [r for r in rows if (r["num_envs"], r["n_agents"]) == ENV_SIZE]
        worst = max(r["fraction_of_env_step"] for r in at_size)
        # minima are the contention-robust estimate when other processes share the CPU
        worst_min = max(r["fraction_of_env_step_min"] for r in at_size)
        verdict = worst <= TARGET
        verdict_min = worst_min <= TARGET
        e2e = step_t["transformed"][0] / base_med - 1.0
        e2e_wrap = step_t["transformed"][0] / step_t["wrapped"][0] - 1.0
        env_result.update(overhead_vs_base=e2e, overhead_vs_wrapper=e2e_wrap)
        print(
            f"\nUAVPathfindingEnv.step, {ENV_SIZE[0]} envs x {ENV_SIZE[1]} UAVs (median / min): "
            f"base {1e3 * base_med:.2f} / {1e3 * base_min:.2f} ms, "
            f"TransformedEnv without transform {1e3 * step_t['wrapped'][0]:.2f} ms, "
            f"with the extended observation {1e3 * step_t['transformed'][0]:.2f} ms"
        )
        print(
            f"end-to-end step overhead: {100 * e2e:+.2f}% vs base, {100 * e2e_wrap:+.2f}% vs the bare wrapper"
        )
        print(
            f"worst transform call at {ENV_SIZE[0]}x{ENV_SIZE[1]} = {100 * worst:.2f}% of a step by "
            f"medians, {100 * worst_min:.2f}% by minima (target <= {100 * TARGET:.0f}%): "
            f"{'PASS' if verdict else 'FAIL'} / {'PASS' if verdict_min else 'FAIL'}"
        )
    print(
        "(building the input tensordict, included above: "
        + ", ".join(f"{k}: {1e3 * v:.3f} ms" for k, v in harness_t.items())
        + ")"
    )

    result = dict(
        benchmark="MeanFieldTransform",
        command=" ".join(["python", *sys.argv]),
        torch=torch.__version__,
        threads=args.threads,
        device=str(device),
        cpu=platform.processor() or platform.machine(),
        cpu_count=os.cpu_count(),
        # other processes may share the CPU: the load average says how much
        load_average_before=list(load_before),
        load_average_after=list(os.getloadavg()),
        repeats=args.repeats,
        rounds=args.rounds,
        warmup=args.warmup,
        transform=rows,
        harness_s=harness_t,
        env_step=env_result,
        target_fraction=TARGET,
        target_met=verdict,
        target_met_by_minima=verdict_min,
        timestamp=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    print(f"wrote {out}")
    return result


if __name__ == "__main__":
    main()
