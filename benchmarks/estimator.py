"""Cost of one DDPG update with the model-based multi-step value target, against TD(0).

    python benchmarks/estimator.py            # writes benchmarks/results/estimator.json
    python benchmarks/estimator.py --repeats 5 --batch-sizes 128

Times one update (loss forward + backward + Adam step of actor and critic) of TorchRL's
multi-agent ``DDPGLoss`` with ``td0`` (the stock TD(0) estimator, the baseline) and with
:class:`~torchrl_ctfde.objectives.MultiStepModelValueEstimator` (``N=5`` or ``adaptive``:
``AdaptiveHorizon(n_base=6, n_max=5, eps1=0.25, eps2=0.66)``) in the stock loss (eq. (20) on the
real transition) or in :class:`~torchrl_ctfde.objectives.MultiStepDDPGLoss` (eq. (19) summed over
the imagined steps), and the world-model update (``ObservationRewardModelLoss``) on its own row.
6 agents with the UAV env's observation and action sizes: actor 256-256, centralised critic
512-512 (per agent or shared), world model 512-512. Medians of ``--repeats`` updates after
``--warmup``, the variants timed round-robin so that load drift hits all alike.
"""
from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from pathlib import Path

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import MultiAgentMLP
from torchrl.objectives import DDPGLoss, SoftUpdate, ValueEstimators

from provenance import source_commit
from torchrl_ctfde.envs import UAVPathfindingEnv
from torchrl_ctfde.modules import ObservationRewardModel
from torchrl_ctfde.objectives import (
    AdaptiveHorizon, MultiStepDDPGLoss, MultiStepModelValueEstimator, ObservationRewardModelLoss)

N_AGENTS = 6
GAMMA = 0.99
KEYS = {k: ("agents", k) for k in ("state_action_value", "reward", "done", "terminated")}


def make_data(n_samples: int, seed: int) -> tuple[TensorDict, str]:
    """Transitions of the UAV env with random actions."""
    env = UAVPathfindingEnv(num_envs=32, n_uavs=N_AGENTS, n_targets=4, seed=seed)
    data = env.rollout(max(1, n_samples // 32), break_when_any_done=False).reshape(-1)
    keep = [("agents", "observation"), ("agents", "action"), ("next", "agents", "observation"),
            ("next", "agents", "reward"), ("next", "agents", "done"), ("next", "agents", "terminated")]
    return data.select(*keep), "UAVPathfindingEnv rollout (random actions)"


def make_loss(loss_cls, obs_dim: int, act_dim: int, shared_critic: bool):
    mlp = dict(depth=2, activation_class=nn.ReLU)
    actor = TensorDictModule(
        nn.Sequential(MultiAgentMLP(obs_dim, act_dim, N_AGENTS, centralized=False, share_params=True, num_cells=256, **mlp),
                      nn.Tanh()),
        in_keys=[("agents", "observation")], out_keys=[("agents", "action")],
    )
    critic = TensorDictModule(
        MultiAgentMLP(obs_dim + act_dim, 1, N_AGENTS, centralized=True, share_params=shared_critic, num_cells=512, **mlp),
        in_keys=[("agents", "observation"), ("agents", "action")], out_keys=[("agents", "state_action_value")],
    )
    loss = loss_cls(actor, critic, delay_value=True)
    loss.set_keys(**KEYS)
    return loss, SoftUpdate(loss, tau=0.01)


def time_interleaved(fns: list, warmup: int, repeats: int) -> list[tuple[float, float]]:
    """``(median, min)`` time of each function, timed round-robin so that load drift hits all alike."""
    for fn in fns:
        for _ in range(warmup):
            fn()
    times = [[] for _ in fns]
    for _ in range(repeats):
        for fn, bucket in zip(fns, times):
            t0 = time.perf_counter()
            fn()
            bucket.append(time.perf_counter() - t0)
    return [(statistics.median(bucket), min(bucket)) for bucket in times]


def make_update(variant, batch, obs_dim, act_dim, shared_critic):
    """One DDPG update (forward, backward, Adam step, target update) and its horizon log."""
    _, loss_cls, horizon = variant
    torch.manual_seed(0)
    loss, updater = make_loss(loss_cls, obs_dim, act_dim, shared_critic)
    if horizon is None:
        loss.make_value_estimator(ValueEstimators.TD0, gamma=GAMMA)
    else:
        world_model = ObservationRewardModel(N_AGENTS, obs_dim, act_dim, num_cells=(512, 512))
        loss.make_value_estimator(MultiStepModelValueEstimator(gamma=GAMMA, value_network=loss.actor_critic,
                                                               world_model=world_model, horizon=horizon))
    optim = torch.optim.Adam(loss.parameters(), lr=1e-3)
    horizons = []

    def update():
        data = batch.clone()
        out = loss(data)
        optim.zero_grad(set_to_none=True)
        (out["loss_value"] + out["loss_actor"]).backward()
        optim.step()
        updater.step()
        if "horizon" in data.keys():
            horizons.append(data["horizon"].float().mean().item())

    return update, horizons


def make_world_model_update(batch, obs_dim, act_dim):
    torch.manual_seed(0)
    wm_loss = ObservationRewardModelLoss(ObservationRewardModel(N_AGENTS, obs_dim, act_dim, num_cells=(512, 512)))
    optim = torch.optim.Adam(wm_loss.parameters(), lr=1e-3)

    def update():
        out = wm_loss(batch)
        optim.zero_grad(set_to_none=True)
        (out["loss_observation"] + out["loss_reward"]).backward()
        optim.step()

    return update


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[128, 1024])
    for flag, default in (("--warmup", 2), ("--repeats", 10), ("--threads", 2)):
        parser.add_argument(flag, type=int, default=default)
    parser.add_argument("--critic", choices=["per-agent", "shared", "both"], default="both",
                        help="per-agent centralised critics (MADDPG, the authors) or one shared centralised critic")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "estimator.json")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    data, source = make_data(max(args.batch_sizes) * 2, seed=0)
    obs_dim, act_dim = data["agents", "observation"].shape[-1], data["agents", "action"].shape[-1]
    adaptive = AdaptiveHorizon(n_base=6, n_max=5, eps1=0.25, eps2=0.66)
    variants = [("td0", DDPGLoss, None), ("N=5 (stock loss)", DDPGLoss, 5), ("adaptive (stock loss)", DDPGLoss, adaptive),
                ("N=5 (equ19 loss)", MultiStepDDPGLoss, 5), ("adaptive (equ19 loss)", MultiStepDDPGLoss, adaptive)]
    critics = {"per-agent": [False], "shared": [True], "both": [False, True]}[args.critic]
    rows, g = [], torch.Generator().manual_seed(1)
    for batch_size in args.batch_sizes:
        batch = data[torch.randint(data.shape[0], (batch_size,), generator=g)]
        for shared in critics:
            updates = [make_update(v, batch, obs_dim, act_dim, shared) for v in variants]
            wm_update = make_world_model_update(batch, obs_dim, act_dim)
            seconds = time_interleaved([u for u, _ in updates] + [wm_update], args.warmup, args.repeats)
            base = seconds[0][0]
            names = [v[0] for v in variants] + ["world-model update (equ21)"]
            logs = [h for _, h in updates] + [None]
            for name, horizons, (median, fastest) in zip(names, logs, seconds):
                mean_n = None if horizons is None else (statistics.mean(horizons) if horizons else 1.0)
                rows.append({"batch": batch_size, "critic": "shared" if shared else "per-agent", "estimator": name,
                             "ms_per_update": 1e3 * median, "ms_min": 1e3 * fastest, "x_td0": median / base,
                             "mean_horizon": mean_n})

    print(f"data: {source}; n_agents={N_AGENTS}, obs_dim={obs_dim}, act_dim={act_dim}; "
          f"threads={args.threads}, median of {args.repeats} after {args.warmup} warm-up")
    print("| batch | critic | estimator | ms / update (median) | min | x TD(0) | mean N |")
    print("|---:|---|---|---:|---:|---:|---:|")
    for r in rows:
        mean_n = "-" if r["mean_horizon"] is None else f"{r['mean_horizon']:.2f}"
        print(f"| {r['batch']} | {r['critic']} | {r['estimator']} | {r['ms_per_update']:.1f} | "
              f"{r['ms_min']:.1f} | {r['x_td0']:.2f} | {mean_n} |")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    meta = {"data": source, "n_agents": N_AGENTS, "obs_dim": obs_dim, "act_dim": act_dim,
            "actor_cells": [256, 256], "critic_cells": [512, 512], "world_model_cells": [512, 512],
            "threads": args.threads, "warmup": args.warmup, "repeats": args.repeats, "torch": torch.__version__,
            "python": platform.python_version(), "machine": platform.machine(),
            "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "commit": source_commit()}
    args.out.write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
