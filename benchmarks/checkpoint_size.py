"""Checkpoint size of the default (MADDPG) training against the frames it holds, beside TorchRL's full-capacity state.

    python benchmarks/checkpoint_size.py                  # 16,000 and 96,000 frames
    python benchmarks/checkpoint_size.py --frames 1600 8000

The default training's components (``examples/ctfde_mpc.py`` without overrides: a 200,000-frame
replay buffer) with ``--frames`` frames of the exploring policy's rollouts in the buffer, written
as the trainer writes them (``harness.write_checkpoint``: the buffer's filled part only), against
TorchRL's own ``ReplayBuffer.state_dict()`` (the storage at full capacity), in the same run.
Prints a table and writes ``benchmarks/results/checkpoint_size.json``.
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import torch

from provenance import source_commit
from torchrl.collectors import Collector

from torchrl_ctfde.training import load_train_config, build_components, build_env
from torchrl_ctfde.training.builders import state_nbytes
from torchrl_ctfde.training.harness import CHECKPOINT, write_checkpoint

RESULTS = Path(__file__).parent / "results"
MB = 1e6


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, nargs="+", default=[16_000, 96_000])
    p.add_argument("--out", type=Path, default=RESULTS / "checkpoint_size.json")
    args = p.parse_args(argv)
    if min(args.frames) < 16:
        p.error("--frames must be >= 16 (one step of the 16 envs)")
    torch.set_num_threads(1)
    cfg = load_train_config()
    if max(args.frames) > cfg.optim.buffer_size:
        p.error(f"--frames must be <= optim.buffer_size ({cfg.optim.buffer_size})")
    torch.manual_seed(0)
    env = build_env(cfg.env, cfg.algo, seed=0)
    parts = build_components(cfg, env)
    collector = Collector(env, parts.policy, frames_per_batch=1600, total_frames=-1)
    batches, rows, filled = iter(collector), [], 0
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for k in sorted(args.frames):
            while filled < k:
                parts.buffer.extend(next(batches).reshape(-1)[: k - filled])
                filled = len(parts.buffer)
            state = parts.state_dict()
            t0 = time.perf_counter()
            write_checkpoint({"frames": filled, "components": state}, tmp, keep=1, previous_frames=None)
            write_s = time.perf_counter() - t0
            size, frame_bytes = (tmp / CHECKPOINT).stat().st_size, state_nbytes(parts.buffer[:filled])
            rest = state_nbytes({k: v for k, v in state.items() if k != "buffer"})
            rows.append({"frames": filled, "checkpoint_mb": size / MB, "buffer_frames_mb": frame_bytes / MB,
                         "networks_optimisers_mb": rest / MB, "ratio_to_content": size / (frame_bytes + rest),
                         "write_s": write_s})
        t0 = time.perf_counter()
        torch.save({**parts.state_dict(), "buffer": parts.buffer.state_dict()}, tmp / "full.pt")
        full_s, full_mb = time.perf_counter() - t0, (tmp / "full.pt").stat().st_size / MB
    collector.shutdown()
    print(f"{'frames':>8} {'ckpt MB':>9} {'buffer MB':>10} {'nets+opt MB':>12} {'ckpt/content':>13} "
          f"{'write s':>8} {'full-capacity MB':>17} {'full/ckpt':>10}")
    for r in rows:
        print(f"{r['frames']:>8} {r['checkpoint_mb']:>9.1f} {r['buffer_frames_mb']:>10.1f} "
              f"{r['networks_optimisers_mb']:>12.1f} {r['ratio_to_content']:>13.2f} {r['write_s']:>8.2f} "
              f"{full_mb:>17.1f} {full_mb / r['checkpoint_mb']:>10.1f}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"source_commit": source_commit(), "buffer_size": cfg.optim.buffer_size,
                                    "full_capacity_mb": full_mb, "full_capacity_write_s": full_s, "rows": rows},
                                   indent=2))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
