"""Per-frame decision latency of the deployment runtime for 3, 12 and 48 UAVs, on one core.

    python benchmarks/deploy_latency.py [--repeats 500] [--no-compile] [--baseline-rev REV | --no-baseline]

An exported random-weight CTFDE actor (256-256, mean field, 5 hazard slots) among 5 hazards,
``torch.set_num_threads(1)``, three runtimes: ``eager``, ``compiled`` (``SwarmRuntime(...,
compile=True)``) and ``aot`` (``compile_decision``: the whole decision compiled ahead of time by
AOTInductor; their commands are checked against the eager ones). Measured per runtime and size:

* ``decision``: :meth:`SwarmRuntime.act` on tensors (observation, mean field, actor, IFDS step);
* ``frame``: :meth:`GroundStation.handle_line`, one JSON motion-capture frame in, the JSON reply out;
* ``split``: medians of each phase of a frame: ``json_in``, ``validation`` (every value in and
  command out, and the station's bookkeeping: the rest of the frame), ``tensors``, ``decision``,
  ``guard`` (commands rounded to 1e-6) and ``json_out``;
* ``baseline``: the frame of the station at git revision ``--baseline-rev`` (default: the
  station before the float32, duplicate-key and arena checks), timed on the same line with its
  calls alternating with ``frame``'s so both see the same load; ``ratio`` = frame / baseline;
* ``per_uav``: :meth:`UAVRuntime.act` for one UAV from its neighbours' messages (eager);
* ``lookahead``: the frame of :meth:`SwarmRuntime.lookahead` (defaults), 6/12/24 UAVs, eager and compiled
  (``compile=True``, compiled for each size first: ``compile_s``), each alternating with the eager lookahead's.

Beside them, one step of an 8-UAV ``UAVPathfindingEnv`` with the same actor; the authors' CTFDE policy takes about
4 ms per 8-UAV step on this machine (quoted, not re-run). Target: ``frame`` at most 1 ms for 12 UAVs (the compiled
lookahead's: 10 ms; ``--lookahead-only`` times it alone). Medians and 90th percentiles after a warm-up; on a loaded machine compare
the ratios within a run. Writes ``benchmarks/results/deploy_latency.json``.
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import os
import platform
import statistics
import subprocess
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
    serve,
)
from torchrl_ctfde.deploy.serve import GroundStation
from torchrl_ctfde.envs.uav_env import UAVPathfindingEnv
from torchrl_ctfde.modules.actor_critic import make_actor

SIZES = (3, 12, 48)
REFERENCE_MS = 2.0 / 500 * 1e3  # authors' CTFDE policy: ~2.0 s per 500-step 8-UAV instance
TARGET_MS, LOOKAHEAD_TARGET_MS = 1.0, 10.0  # ms per 12-UAV frame: the actor's, the lookahead's
N_SLOTS, N_HAZARDS = 5, 5
MEAN_FIELD = {"radius": 2.0}
REPO = Path(__file__).resolve().parent.parent
BASELINE_REV = "778efef262dde5e375f867c2827030f1b89243a3"  # the station before the float32 / duplicate / arena checks
PHASES = ("json_in", "validation", "tensors", "decision", "guard", "json_out")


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


def timed_pair(fn, other, repeats: int, warmup: int) -> tuple[dict, dict]:
    """:func:`timed` of ``fn`` and ``other`` called alternately, so that both see the same load."""
    for _ in range(warmup):
        fn()
        other()
    times: tuple[list, list] = ([], [])
    for _ in range(repeats):
        for f, t in ((fn, times[0]), (other, times[1])):
            t0 = time.perf_counter()
            f()
            t.append(time.perf_counter() - t0)
    out = []
    for t in times:
        t.sort()
        out.append({"median_ms": statistics.median(t) * 1e3, "p90_ms": t[int(0.9 * (len(t) - 1))] * 1e3})
    return out[0], out[1]


def swarm_state(n: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    # a dense swarm, so that neighbourhoods and the mean field are not empty
    side = max(2.0, (n / 3) ** 0.5 * 1.2)
    lo = torch.tensor([-side, -side, 1.0])
    pos = lo + torch.rand(n, 3, generator=g) * torch.tensor([2 * side, 2 * side, 2.0])
    vel = torch.randn(n, 3, generator=g) * 0.3
    goal = pos + torch.tensor([3.0, 0.0, 0.0])
    goal[:, 0] = goal[:, 0].clamp(max=4.5)  # inside the arena: the station refuses targets outside it
    hz = lo + torch.rand(N_HAZARDS, 3, generator=g) * torch.tensor([2 * side, 2 * side, 2.0])
    return pos, vel, pos - 1.0, goal, hz


def swarm_frames(pos, vel, start, goal, hz) -> tuple[dict, str]:
    """The first frame (starts, targets, hazards) of a :func:`swarm_state` and a frame line of it at ``pos``."""
    ids, hazards = [f"cf{i}" for i in range(len(pos))], [{"position": h, "radius": 0.5} for h in hz.tolist()]
    first = {"uavs": dict(zip(ids, start.tolist())), "hazards": hazards, "targets": dict(zip(ids, goal.tolist()))}
    return first, json.dumps({"frame": 1, "t": 0.2, "uavs": dict(zip(ids, pos.tolist())), "hazards": hazards})


def lookahead_rows(actor: SwarmRuntime, repeats: int, warmup: int) -> list:
    """The lookahead's station frame, eager and compiled, beside ``actor``'s, timed alternately, for 6, 12 and 24 UAVs."""
    rows = []
    for n in (6, 12, 24):
        first, line = swarm_frames(*swarm_state(n))
        compiled = SwarmRuntime.lookahead(compile=True)
        t0 = time.perf_counter()
        compiled.warmup(n_uavs=n)
        compile_s = time.perf_counter() - t0
        stations = [GroundStation(rt) for rt in (SwarmRuntime.lookahead(), compiled, actor)]
        assert all(s.handle_frame(first) and s.handle_line(line)["ok"] for s in stations)
        frames = [lambda s=s: serve._dumps(s.handle_line(line)) for s in stations]
        la, lc = timed_pair(frames[0], frames[1], repeats, warmup)
        _, ac = timed_pair(frames[0], frames[2], repeats, warmup)
        rows.append({"n_uavs": n, "frame": la, "compiled_frame": lc, "actor_frame": ac, "compile_s": compile_s,
                     "compiled_speedup": la["median_ms"] / lc["median_ms"], "ratio": la["median_ms"] / ac["median_ms"]})
        print(f"lookahead | {n:>4} | frame {la['median_ms']:7.3f} ms (p90 {la['p90_ms']:7.3f}) | compiled "
              f"{lc['median_ms']:7.3f} ms (p90 {lc['p90_ms']:7.3f}, x{rows[-1]['compiled_speedup']:.1f}, compiled in "
              f"{compile_s:.0f} s) | eager actor's {ac['median_ms']:6.3f} ms", flush=True)
    return rows


def load_baseline(rev: str):
    """The ``serve`` module at git revision ``rev`` of this repository (``None`` when unavailable)."""
    try:
        source = subprocess.run(["git", "show", f"{rev}:torchrl_ctfde/deploy/serve.py"], cwd=REPO, check=True,
                                capture_output=True, text=True).stdout
    except (OSError, subprocess.CalledProcessError) as err:
        print(f"no baseline: cannot read serve.py at {rev}: {err}", file=sys.stderr)
        return None
    spec = importlib.util.spec_from_loader(f"serve_at_{rev[:7]}", loader=None)
    module = importlib.util.module_from_spec(spec)
    exec(compile(source, f"{rev[:7]}:torchrl_ctfde/deploy/serve.py", "exec"), module.__dict__)  # noqa: S102
    return module


def frame_split(station: GroundStation, line: str, repeats: int, warmup: int) -> dict:
    """Median milliseconds of each phase of ``station`` answering ``line`` (see the module docstring)."""
    spent: dict[str, float] = {}

    def timing(name, fn):
        def timed_fn(*args, **kwargs):
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                spent[name] = spent.get(name, 0.0) + time.perf_counter() - t0
        return timed_fn

    runtime, decode = station.runtime, serve._decode
    serve._decode = timing("json_in", decode)
    station._decide = timing("decide", station._decide)
    station._guard = timing("guard", station._guard)
    runtime.act = timing("decision", runtime.act)
    samples = {name: [] for name in PHASES}
    try:
        for k in range(warmup + repeats):
            spent.clear()
            t0 = time.perf_counter()
            reply = station.handle_line(line)
            t1 = time.perf_counter()
            serve._dumps(reply)
            t2 = time.perf_counter()
            if k < warmup:
                continue
            got = {"json_in": spent["json_in"], "tensors": spent["decide"] - spent["decision"],
                   "decision": spent["decision"], "guard": spent["guard"], "json_out": t2 - t1}
            got["validation"] = (t1 - t0) - spent["json_in"] - spent["decide"] - spent["guard"]
            for name in PHASES:
                samples[name].append(got[name])
    finally:
        serve._decode = decode
        del station._decide, station._guard, runtime.act
    return {name: statistics.median(v) * 1e3 for name, v in samples.items()}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=500)
    parser.add_argument("--warmup", type=int, default=50)
    parser.add_argument("--out", default="benchmarks/results/deploy_latency.json")
    parser.add_argument("--no-compile", action="store_true", help="skip the compiled runtimes")
    parser.add_argument("--baseline-rev", default=BASELINE_REV,
                        help="git revision whose ground station is timed beside this one")
    parser.add_argument("--no-baseline", action="store_true", help="skip the baseline station")
    parser.add_argument("--lookahead-only", action="store_true", help="time the lookahead's frames only")
    args = parser.parse_args(argv)
    baseline = None if args.no_baseline else load_baseline(args.baseline_rev)
    torch.set_num_threads(1)
    torch.manual_seed(0)
    dim = 2 * (12 + 4 * N_SLOTS) + 1
    ckpt = make_checkpoint(make_actor(dim), observation_dim=dim, num_cells=[256, 256], mean_field=MEAN_FIELD,
                           scenario={})
    with tempfile.TemporaryDirectory() as tmp:
        path = export_policy(ckpt, Path(tmp) / "policy.pt2")
        runtimes = {"eager": SwarmRuntime.load(path)}
        compile_s = {}
        if not (args.no_compile or args.lookahead_only):
            runtimes["compiled"] = SwarmRuntime.load(path, compile=True)
            compile_s["compiled"] = runtimes["compiled"].warmup()
            t0 = time.perf_counter()
            decision = compile_decision(path, Path(tmp) / "decision.pt2")
            compile_s["aot"] = time.perf_counter() - t0
            runtimes["aot"] = SwarmRuntime.load(path, decision=decision)

    command = "python benchmarks/deploy_latency.py " + " ".join(sys.argv[1:] if argv is None else argv)
    la_rows = lookahead_rows(runtimes["eager"], args.repeats // 5, args.warmup // 5)
    met = la_rows[1]["compiled_frame"]["median_ms"] <= LOOKAHEAD_TARGET_MS
    lookahead = {"command": command, "load_average": list(os.getloadavg()), "rows": la_rows,
                 "target": {"n_uavs": 12, "frame_ms": LOOKAHEAD_TARGET_MS, "met": met}}
    print(f"target: compiled lookahead frame <= {LOOKAHEAD_TARGET_MS:g} ms for 12 UAVs: {'met' if met else 'NOT met'}")
    out = Path(args.out)
    if args.lookahead_only:  # the rest of the results is kept from the last full run
        out.write_text(json.dumps({**json.loads(out.read_text()), "lookahead": lookahead}, indent=2) + "\n")
        return 0
    rows = []
    for variant, runtime in runtimes.items():
        uav = UAVRuntime(runtime)
        for n in SIZES:
            pos, vel, start, goal, hz = swarm_state(n)
            if variant != "eager":  # same commands as the eager runtime, to float32 rounding
                ref = runtimes["eager"].act(pos, vel, start, goal, hz).command
                torch.testing.assert_close(runtime.act(pos, vel, start, goal, hz).command, ref, rtol=0, atol=1e-5)
            decision = timed(lambda: runtime.act(pos, vel, start, goal, hz), args.repeats, args.warmup)

            first, line = swarm_frames(pos, vel, start, goal, hz)
            station = GroundStation(runtime)
            station.handle_frame(first)
            assert station.handle_line(line)["ok"], station.handle_line(line)["errors"]
            row = {"runtime": variant, "n_uavs": n, "decision": decision}
            if baseline is None:
                row["frame"] = timed(lambda: serve._dumps(station.handle_line(line)), args.repeats, args.warmup)
            else:  # the baseline station, same runtime, same line, timed alternately with this one
                old = baseline.GroundStation(runtime)
                old.handle_frame(first)
                assert old.handle_line(line)["ok"]
                row["frame"], row["baseline_frame"] = timed_pair(
                    lambda: serve._dumps(station.handle_line(line)), lambda: json.dumps(old.handle_line(line)),
                    args.repeats, args.warmup)
                row["ratio"] = row["frame"]["median_ms"] / row["baseline_frame"]["median_ms"]
            row["split_ms"] = frame_split(station, line, args.repeats, args.warmup)

            msgs = torch.stack([uav.observe(pos[j], start[j], goal[j], vel[j], hz) for j in range(n)])
            per_uav = timed(
                lambda: uav.act(pos[0], vel[0], start[0], goal[0], pos[1:], vel[1:], msgs[1:], hz, swarm_size=n),
                args.repeats, args.warmup,
            )
            row["per_uav"] = per_uav
            rows.append(row)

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
              f"{'baseline frame ms':>19} | {'ratio':>5} | {'per-UAV ms':>19} | {'ref/frame':>9}")
    print(header)
    print("-" * len(header))
    for r in rows:
        cells = [f"{r[k]['median_ms']:6.3f} (p90 {r[k]['p90_ms']:6.3f})" if k in r else "-"
                 for k in ("decision", "frame", "baseline_frame", "per_uav")]
        ratio = f"{r['ratio']:5.2f}" if "ratio" in r else "    -"
        print(f"{r['runtime']:>8} | {r['n_uavs']:>4} | " + " | ".join(f"{c:>19}" for c in cells[:3])
              + f" | {ratio} | {cells[3]:>19} | {REFERENCE_MS / r['frame']['median_ms']:8.1f}x")
    print("split of the frame, median ms per phase (" + ", ".join(PHASES) + "):")
    for r in rows:
        s = r["split_ms"]
        print(f"{r['runtime']:>8} | {r['n_uavs']:>4} | " + " | ".join(f"{name} {s[name]:.3f}" for name in PHASES)
              + f" | sum {sum(s.values()):.3f}")
    print(f"target: frame <= {TARGET_MS} ms for 12 UAVs: {'met' if meets else 'NOT met'} "
          f"({best['runtime']}: {best['frame']['median_ms']:.3f} ms)")

    result = {
        "benchmark": "deploy_latency",
        "command": command,
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "cpu": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "load_average": list(os.getloadavg()),
        "repeats": args.repeats,
        "warmup": args.warmup,
        "baseline_rev": None if baseline is None else args.baseline_rev,
        "phases": list(PHASES),
        "policy": {"num_cells": [256, 256], "observation_dim": dim, "mean_field": MEAN_FIELD, "hazards": N_HAZARDS,
                   "format": "torch.export"},
        "reference": {"what": "authors' CTFDE policy, 8 UAVs, 2.0 s per 500 steps (DESIGN.md section 7), quoted",
                      "ms_per_step": REFERENCE_MS},
        "env_step_8_uavs_ms": env_ms,
        "compile_s": compile_s,
        "target": {"n_uavs": 12, "frame_ms": TARGET_MS, "met": meets, "by": best["runtime"]},
        "rows": rows,
        "lookahead": lookahead,
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
