"""Throughput of a full ``UAVPathfindingEnv.step`` beside VMAS ``navigation`` and the bare IFDS kernel.

    python benchmarks/env_throughput.py                  # 1, 1024, 4096 envs, 8 UAVs, 5 hazards
    python benchmarks/env_throughput.py --envs 1 256 --repeats 3

Each row times ``env.step`` through TorchRL's ``EnvBase.step``, eager and with
``compile_transition=True`` (inductor; compile time excluded), (observation, IFDS, reward,
hazard schedule, TensorDict packing) for ours and for ``VmasEnv("navigation", n_agents=8)`` in the
same process, and the bare batched kernel ``ifds_velocity`` (8 UAVs x 12 obstacles). Medians of
``--repeats`` timed blocks after a warm-up. ``world ms`` times the eager step with the world-frame
tangent (the ablation) right after the default obstacle-frame one, ``obst./world`` is their
ratio. Where the time of a step goes is in the columns:
``ms/step`` (``env.step``), ``_step ms`` (the env's own part, without TorchRL's ``EnvBase.step``)
and, for the compiled env, ``trans. ms`` (the compiled transition alone, without the TensorDict
packing, action check and hazard schedule). Writes ``benchmarks/results/env_throughput.json``.
"""
from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from pathlib import Path

import torch

from provenance import source_commit
from torchrl_ctfde.envs import ScenarioConfig, UAVPathfindingEnv, ifds_velocity

RESULTS = Path(__file__).parent / "results"


def _time(fn, steps: int, repeats: int, warmup: int = 3) -> float:
    """Median seconds per call of ``fn`` over ``repeats`` blocks of ``steps`` calls."""
    for _ in range(warmup):
        fn()
    blocks = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(steps):
            fn()
        blocks.append((time.perf_counter() - t0) / steps)
    return statistics.median(blocks)


def _step_fresh(env, td) -> None:
    # a rollout steps the output of step_mdp, which has no "next" entry; re-stepping a
    # tensordict that still holds one would also time TorchRL's merge of a preset "next"
    if "next" in td.keys():
        del td["next"]
    env.step(td)


def _steps_for(num_envs: int) -> int:
    return max(5, min(300, 40_000 // max(num_envs, 1)))


def bench_ours(num_envs: int, n_uavs: int, n_hazards: int, repeats: int, device: str, compiled: bool = False,
               tangent_frame: str = "obstacle") -> dict:
    env = UAVPathfindingEnv(
        num_envs=num_envs, n_uavs=n_uavs, n_targets=4, n_hazards=(n_hazards, n_hazards),
        change_interval=15, max_steps=10**9, device=device, seed=0, compile_transition=compiled,
        scenario=ScenarioConfig(tangent_frame=tangent_frame),
    )
    td = env.reset()
    gen = torch.Generator(device=device).manual_seed(0)
    td.set(("agents", "action"), 0.1 + 2.9 * torch.rand(num_envs, n_uavs, 3, generator=gen, device=device))
    sec = _time(lambda: _step_fresh(env, td), _steps_for(num_envs), repeats)
    inner = _time(lambda: env._step(td), _steps_for(num_envs), repeats)
    action = td.get(("agents", "action"))
    transition = _time(lambda: env._advance(action, {}), _steps_for(num_envs), repeats)
    return {"step_s": sec, "inner_step_s": inner, "transition_s": transition}


def bench_vmas(num_envs: int, n_agents: int, repeats: int, device: str) -> dict | None:
    try:
        from torchrl.envs.libs.vmas import VmasEnv
    except ImportError:  # pragma: no cover - vmas is in the benchmarks extra
        return None
    env = VmasEnv("navigation", num_envs=num_envs, n_agents=n_agents, device=device, continuous_actions=True, seed=0)
    td = env.reset()
    td = env.rand_action(td)
    sec = _time(lambda: _step_fresh(env, td), _steps_for(num_envs), repeats)
    return {"step_s": sec}


def bench_kernel(num_envs: int, n_uavs: int, n_obstacles: int, repeats: int, device: str) -> dict:
    gen = torch.Generator(device=device).manual_seed(0)
    B = (num_envs, n_uavs)
    rand = lambda *s: torch.rand(*s, generator=gen, device=device)  # noqa: E731
    p, goal = rand(*B, 3) * 8 - 4, rand(*B, 3) * 8 - 4
    action = 0.1 + 2.9 * rand(*B, 3)
    centres = rand(*B, n_obstacles, 3) * 8 - 4
    radius = torch.full((n_obstacles,), 0.7, device=device)
    mask = rand(*B, n_obstacles) < 0.8
    vel = rand(*B, n_obstacles, 3) - 0.5
    args = (p, goal, action, centres, radius, mask, vel)
    sec = _time(lambda: ifds_velocity(*args), _steps_for(num_envs), repeats)
    return {"step_s": sec}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--envs", type=int, nargs="+", default=[1, 1024, 4096])
    for flag, default in (("--n-uavs", 8), ("--n-hazards", 5), ("--repeats", 5), ("--threads", 2)):
        parser.add_argument(flag, type=int, default=default)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--no-vmas", action="store_true")
    parser.add_argument("--no-compile", action="store_true", help="skip the compile_transition=True rows")
    parser.add_argument("--out", default=str(RESULTS / "env_throughput.json"))
    args = parser.parse_args(argv)
    if any(b < 1 for b in args.envs):
        parser.error("--envs: every value must be >= 1")
    torch.set_num_threads(args.threads)
    rows = []
    header = (f"{'envs':>6} | {'ours env-steps/s':>16} {'agent-steps/s':>14} {'ms/step':>8} {'_step ms':>8} "
              f"{'world ms':>8} {'obst./world':>11} | {'compiled env-steps/s':>20} {'ms/step':>8} {'_step ms':>8} "
              f"{'trans. ms':>9} | {'VMAS env-steps/s':>16} {'ours/VMAS':>9} {'compiled/VMAS':>13} | "
              f"{'kernel env-steps/s':>18}")
    print(f"UAVPathfindingEnv vs VMAS navigation, {args.n_uavs} agents, {args.n_hazards} hazards, "
          f"{args.threads} threads, {platform.processor() or platform.machine()}")
    print(header)
    print("-" * len(header))
    for num_envs in args.envs:
        run = (num_envs, args.n_uavs, args.n_hazards, args.repeats, args.device)
        ours, world = bench_ours(*run), bench_ours(*run, tangent_frame="world")
        comp = None if args.no_compile else bench_ours(*run, compiled=True)
        vmas = None if args.no_vmas else bench_vmas(num_envs, args.n_uavs, args.repeats, args.device)
        kernel = bench_kernel(num_envs, args.n_uavs, args.n_uavs - 1 + args.n_hazards, args.repeats, args.device)
        row = {
            "num_envs": num_envs,
            "ours_env_steps_per_s": num_envs / ours["step_s"],
            "ours_agent_steps_per_s": num_envs * args.n_uavs / ours["step_s"],
            "ours_ms_per_step": ours["step_s"] * 1e3,
            "ours_inner_ms_per_step": ours["inner_step_s"] * 1e3,
            "world_frame_ms_per_step": world["step_s"] * 1e3,
            "obstacle_over_world": ours["step_s"] / world["step_s"],
            "compiled_env_steps_per_s": None if comp is None else num_envs / comp["step_s"],
            "compiled_ms_per_step": None if comp is None else comp["step_s"] * 1e3,
            "compiled_inner_ms_per_step": None if comp is None else comp["inner_step_s"] * 1e3,
            "ours_transition_ms": ours["transition_s"] * 1e3,
            "compiled_transition_ms": None if comp is None else comp["transition_s"] * 1e3,
            "vmas_env_steps_per_s": None if vmas is None else num_envs / vmas["step_s"],
            "ours_over_vmas": None if vmas is None else vmas["step_s"] / ours["step_s"],
            "compiled_over_vmas": None if vmas is None or comp is None else vmas["step_s"] / comp["step_s"],
            "kernel_env_steps_per_s": num_envs / kernel["step_s"],
        }
        rows.append(row)
        fmt = lambda x, spec: "n/a".rjust(len(format(0.0, spec))) if x is None else format(x, spec)  # noqa: E731
        print(
            f"{num_envs:>6} | {row['ours_env_steps_per_s']:16.0f} {row['ours_agent_steps_per_s']:14.0f} "
            f"{row['ours_ms_per_step']:8.3f} {row['ours_inner_ms_per_step']:8.3f} "
            f"{row['world_frame_ms_per_step']:8.3f} {row['obstacle_over_world']:11.3f} | "
            f"{fmt(row['compiled_env_steps_per_s'], '20.0f')} {fmt(row['compiled_ms_per_step'], '8.3f')} "
            f"{fmt(row['compiled_inner_ms_per_step'], '8.3f')} {fmt(row['compiled_transition_ms'], '9.3f')} | "
            f"{fmt(row['vmas_env_steps_per_s'], '16.0f')} {fmt(row['ours_over_vmas'], '9.2f')} "
            f"{fmt(row['compiled_over_vmas'], '13.2f')} | {row['kernel_env_steps_per_s']:18.0f}"
        )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    meta = {
        "n_uavs": args.n_uavs, "n_hazards": args.n_hazards, "threads": args.threads, "device": args.device,
        "torch": torch.__version__, "repeats": args.repeats, "commit": source_commit(),
    }
    out.write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
