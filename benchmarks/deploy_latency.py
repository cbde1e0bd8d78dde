"""Per-frame decision latency of the deployment runtime for 3, 12 and 48 UAVs, on one core.

Measured, with ``torch.set_num_threads(1)`` and an exported random-weight CTFDE actor (256-256,
mean field, 5 hazard slots) among 5 hazards:

* ``decision``: :meth:`SwarmRuntime.act` on tensors (observation, mean field, actor, IFDS step);
* ``frame``: :meth:`GroundStation.handle_line`, one JSON motion-capture frame in, the JSON reply
  out (what ``python -m torchrl_ctfde.deploy.serve`` spends per frame);
* ``per_uav``: :meth:`UAVRuntime.act` for one UAV from its neighbours' messages (on-board cost).

Each for three runtimes: ``eager`` (the default), ``compiled`` (``SwarmRuntime(...,
compile=True)``: ``torch.compile`` with dynamic shapes, compiled before timing) and ``aot``
(``SwarmRuntime(..., decision=compile_decision(...))``: the whole decision compiled ahead of time
by AOTInductor); the commands of the compiled ones are checked against the eager ones. The
per-UAV runtime is eager in all three (``per_uav`` repeats it).

Reference: the authors' trained CTFDE policy executes a 500-step 8-UAV instance in about 2.0 s on
this machine (``DESIGN.md`` section 7), about 4 ms per 8-UAV step, quoted, not re-run. Measured
beside it in the same run: one step of ``UAVPathfindingEnv`` (8 UAVs, 1 env, kinematic) with the
same actor. Target: ``frame`` at most 1 ms for 12 UAVs. Timings are medians (and 90th
percentiles) over repeats after a warm-up.

Usage::

    python benchmarks/deploy_latency.py [--repeats 500] [--no-compile] [--out benchmarks/results/deploy_latency.json]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

from torchrl_ctfde.deploy import (
    SwarmRuntime,
    UAVRuntime,
    build_actor,
    compile_decision,
    export_policy,
    make_checkpoint,
)
from torchrl_ctfde.deploy.serve import GroundStation
from torchrl_ctfde.envs.uav_env import UAVPathfindingEnv
from torchrl_ctfde.modules.actor_critic import make_actor

SIZES = (3, 12, 48)
REFERENCE_MS = 2.0 / 500 * 1e3  # authors' CTFDE policy: ~2.0 s per 500-step 8-UAV instance
TARGET_MS = 1.0
N_SLOTS, N_HAZARDS = 5, 5
MEAN_FIELD = {"radius": 2.0}


def timed(fn, repeats: int, warmup: int) -> dict:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    times.sort()
    return {"median_ms": statistics.median(times) * 1e3, "p90_ms": times[int(0.9 * (len(times) - 1))] * 1e3}


def swarm_state(n: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    # a dense swarm, so that neighbourhoods and the mean field are not empty
    side = max(2.0, (n / 3) ** 0.5 * 1.2)
    lo = torch.tensor([-side, -side, 1.0])
    pos = lo + torch.rand(n, 3, generator=g) * torch.tensor([2 * side, 2 * side, 2.0])
    vel = torch.randn(n, 3, generator=g) * 0.3
    goal = pos + torch.tensor([3.0, 0.0, 0.0])
    hz = lo + torch.rand(N_HAZARDS, 3, generator=g) * torch.tensor([2 * side, 2 * side, 2.0])
    return pos, vel, pos - 1.0, goal, hz


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=500)
    parser.add_argument("--warmup", type=int, default=50)
    parser.add_argument("--out", default="benchmarks/results/deploy_latency.json")
    parser.add_argument("--no-compile", action="store_true", help="skip the compiled runtimes")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    torch.manual_seed(0)
    dim = 2 * (12 + 4 * N_SLOTS) + 1
    ckpt = make_checkpoint(make_actor(dim), observation_dim=dim, num_cells=[256, 256], mean_field=MEAN_FIELD,
                           scenario={})
    with tempfile.TemporaryDirectory() as tmp:
        path = export_policy(ckpt, Path(tmp) / "policy.pt2")
        runtimes = {"eager": SwarmRuntime.load(path)}
        compile_s = {}
        if not args.no_compile:
            runtimes["compiled"] = SwarmRuntime.load(path, compile=True)
            compile_s["compiled"] = runtimes["compiled"].warmup()
            t0 = time.perf_counter()
            decision = compile_decision(path, Path(tmp) / "decision.pt2")
            compile_s["aot"] = time.perf_counter() - t0
            runtimes["aot"] = SwarmRuntime.load(path, decision=decision)

    rows = []
    for variant, runtime in runtimes.items():
        uav = UAVRuntime(runtime)
        for n in SIZES:
            pos, vel, start, goal, hz = swarm_state(n)
            if variant != "eager":  # same commands as the eager runtime, to float32 rounding
                ref = runtimes["eager"].act(pos, vel, start, goal, hz).command
                torch.testing.assert_close(runtime.act(pos, vel, start, goal, hz).command, ref, rtol=0, atol=1e-5)
            decision = timed(lambda: runtime.act(pos, vel, start, goal, hz), args.repeats, args.warmup)

            station = GroundStation(runtime)
            ids = [f"cf{i}" for i in range(n)]
            hazards = [{"position": h, "radius": 0.5} for h in hz.tolist()]
            station.handle_frame({"uavs": dict(zip(ids, start.tolist())), "hazards": hazards,
                                  "targets": dict(zip(ids, goal.tolist()))})
            line = json.dumps({"frame": 1, "t": 0.2, "uavs": dict(zip(ids, pos.tolist())), "hazards": hazards})
            frame = timed(lambda: json.dumps(station.handle_line(line)), args.repeats, args.warmup)
            assert station.handle_line(line)["ok"]

            msgs = torch.stack([uav.observe(pos[j], start[j], goal[j], vel[j], hz) for j in range(n)])
            per_uav = timed(
                lambda: uav.act(pos[0], vel[0], start[0], goal[0], pos[1:], vel[1:], msgs[1:], hz, swarm_size=n),
                args.repeats, args.warmup,
            )
            rows.append({"runtime": variant, "n_uavs": n, "decision": decision, "frame": frame, "per_uav": per_uav})

    # local baseline, same run: one env step, 8 UAVs, with a 256-256 actor on the env's z^i
    env = UAVPathfindingEnv(num_envs=1, n_uavs=8, n_targets=4, mode="ctfde", n_observed_hazards=N_SLOTS, seed=0)
    env_actor, _ = build_actor(make_checkpoint(make_actor(env.observation_dim), observation_dim=env.observation_dim,
                                               num_cells=[256, 256], mean_field=None, scenario={}))
    td = env.reset()

    def env_step():
        nonlocal td
        with torch.no_grad():
            td = env.step(env_actor(td))["next"]
        if bool(td["done"].any()):
            td = env.reset()

    env_ms = timed(env_step, max(args.repeats // 5, 50), 10)

    best = min((r for r in rows if r["n_uavs"] == 12), key=lambda r: r["frame"]["median_ms"])
    meets = best["frame"]["median_ms"] <= TARGET_MS
    print(f"deploy latency, 1 thread, torch {torch.__version__}, load average {os.getloadavg()[0]:.2f}, "
          f"compile s: {', '.join(f'{k} {v:.1f}' for k, v in compile_s.items()) or '-'}")
    print(f"reference: authors' CTFDE policy ~{REFERENCE_MS:.1f} ms per 8-UAV step (quoted); "
          f"UAVPathfindingEnv step, 8 UAVs, same run: {env_ms['median_ms']:.3f} ms")
    header = (f"{'runtime':>8} | {'UAVs':>4} | {'decision ms':>19} | {'frame (JSON) ms':>19} | "
              f"{'per-UAV ms':>19} | {'ref/frame':>9}")
    print(header)
    print("-" * len(header))
    for r in rows:
        cells = [f"{r[k]['median_ms']:6.3f} (p90 {r[k]['p90_ms']:6.3f})" for k in ("decision", "frame", "per_uav")]
        print(f"{r['runtime']:>8} | {r['n_uavs']:>4} | " + " | ".join(f"{c:>19}" for c in cells)
              + f" | {REFERENCE_MS / r['frame']['median_ms']:8.1f}x")
    print(f"target: frame <= {TARGET_MS} ms for 12 UAVs: {'met' if meets else 'NOT met'} "
          f"({best['runtime']}: {best['frame']['median_ms']:.3f} ms)")

    result = {
        "benchmark": "deploy_latency",
        "command": "python benchmarks/deploy_latency.py " + " ".join(sys.argv[1:] if argv is None else argv),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "cpu": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "load_average": list(os.getloadavg()),
        "repeats": args.repeats,
        "warmup": args.warmup,
        "policy": {"num_cells": [256, 256], "observation_dim": dim, "mean_field": MEAN_FIELD, "hazards": N_HAZARDS,
                   "format": "torch.export"},
        "reference": {"what": "authors' CTFDE policy, 8 UAVs, 2.0 s per 500 steps (DESIGN.md section 7), quoted",
                      "ms_per_step": REFERENCE_MS},
        "env_step_8_uavs_ms": env_ms,
        "compile_s": compile_s,
        "target": {"n_uavs": 12, "frame_ms": TARGET_MS, "met": meets, "by": best["runtime"]},
        "rows": rows,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
