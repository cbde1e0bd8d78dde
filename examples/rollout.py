"""Roll out the fixed-parameter IFDS planner on the default scenario; write a CSV and a Fig.-3-style plot.

    python examples/rollout.py                       # 8 instances of the U6/V15 scenario
    python examples/rollout.py env.change_interval=5 env.dynamics=point_mass env.num_envs=32
    python examples/rollout.py mode=ctfde            # each UAV plans around the neighbours it hears

Outputs land in hydra's run directory (``outputs/<date>/<time>/``): ``episodes.csv`` (one row per
instance: success, steps, return, collisions, path length, ...) and ``trajectories.png``.
"""
import csv
import time
from pathlib import Path

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from torchrl_ctfde.config import make_env, register_configs
from torchrl_ctfde.evaluation import METRIC_NAMES, episode_metrics, plot_trajectories_3d, rollout_episodes
from torchrl_ctfde.planners import FixedIFDSPolicy

register_configs()


@hydra.main(config_path="../conf", config_name="rollout", version_base="1.3")
def main(cfg: DictConfig) -> None:
    env = make_env(cfg.env, mode=cfg.mode)
    policy = FixedIFDSPolicy(action=list(cfg.action))
    if not 0 <= cfg.plot_env < env.num_envs:
        raise ValueError(f"plot_env must be in [0, env.num_envs={env.num_envs}), got {cfg.plot_env}.")
    out_dir = Path(HydraConfig.get().runtime.output_dir)
    t0 = time.perf_counter()
    with torch.no_grad():
        rollout = rollout_episodes(env, policy, progress=True)
    elapsed = time.perf_counter() - t0
    rows = episode_metrics(rollout)
    with open(out_dir / "episodes.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=["instance", *METRIC_NAMES])
        writer.writeheader()
        for i, row in enumerate(rows):
            writer.writerow({"instance": i, **row})
    plot = plot_trajectories_3d(
        rollout,
        out_dir / "trajectories.png",
        env_index=cfg.plot_env,
        title=f"Fixed IFDS, U{env.n_uavs} V{env.change_interval}, instance {cfg.plot_env}",
    )
    mean = lambda k: sum(r[k] for r in rows) / len(rows)  # noqa: E731
    print(
        f"{len(rows)} instances in {elapsed:.2f} s: success {mean('success'):.2f}, "
        f"return {mean('return'):.2f}, collisions {mean('collisions'):.2f}, steps {mean('steps'):.0f}"
    )
    print(f"wrote {out_dir / 'episodes.csv'} and {plot}")


if __name__ == "__main__":
    main()
