"""Probe of issue 12: can any state-dependent policy of this observation beat the tuned constant?

Gradient-free search (the cross-entropy method) over a linear residual around the tuned constant,
``a = clamp(a0 + r tanh(W z + b), 0.1, 3.0)`` on each UAV's own (relative) observation ``z``. Every
candidate of a generation flies the same training-side instances in one batched env (seeds
50000+, disjoint from the validation 40000+ and held-out 10000+ instances); the score is the
return per UAV minus 2 per collision, as the tuned constant's grid search scores. The final mean
is flown on the 100 held-out instances, paired against the tuned constant. A measurement, not a
library feature (benchmarks/README, issue 12).

    python benchmarks/policy_search_probe.py [--generations 15] [--population 16] [--instances 16]
"""
import argparse
import json
import sys
import time
from pathlib import Path

import torch
from tensordict.nn import TensorDictModuleBase

from torchrl_ctfde.envs import UAVPathfindingEnv
from torchrl_ctfde.envs.uav_env import ACTION_HIGH, ACTION_LOW
from torchrl_ctfde.evaluation import episode_summary, reset_instances
from torchrl_ctfde.planners import FixedIFDSPolicy
from torchrl_ctfde.planners.tuned_ifds import COLLISION_PENALTY

sys.path.insert(0, str(Path(__file__).resolve().parent))
from learning import _fly, ci95  # noqa: E402
from provenance import source_commit  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
TUNED = (0.825, 3.0, 3.0)


class LinearResidual(TensorDictModuleBase):
    """One linear residual per env: env ``e`` flies ``clamp(a0 + r tanh(W_e z + b_e))``."""

    in_keys = [("agents", "observation")]
    out_keys = [("agents", "action")]

    def __init__(self, weights: torch.Tensor, bias: torch.Tensor, scale: float):
        super().__init__()
        self.weights, self.bias, self.scale = weights, bias, scale  # [E, 3, d], [E, 3]
        self.center = torch.tensor(TUNED)

    def forward(self, td):
        z = td.get(("agents", "observation"))  # [E, n, d]
        pre = torch.einsum("ead,end->ena", self.weights, z) + self.bias.unsqueeze(1)
        td.set(("agents", "action"), (self.center + self.scale * torch.tanh(pre)).clamp(ACTION_LOW, ACTION_HIGH))
        return td


def fly(env, policy, seeds):
    with torch.no_grad():
        out = episode_summary(env, policy, tensordict=reset_instances(env, seeds))
    return out["return"], out["collisions"]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--generations", type=int, default=15)
    p.add_argument("--population", type=int, default=16)
    p.add_argument("--elite", type=int, default=4)
    p.add_argument("--instances", type=int, default=16, help="training-side instances per candidate")
    p.add_argument("--scale", type=float, default=0.75, help="residual bound r (action units)")
    p.add_argument("--sigma", type=float, default=0.5, help="initial search std of W and b")
    p.add_argument("--max-steps", type=int, default=300)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--resample", action="store_true",
                   help="fresh training-side instances every generation (else the same ones throughout)")
    p.add_argument("--out", type=Path, default=RESULTS / "policy_search_probe.json")
    args = p.parse_args(argv)
    torch.manual_seed(args.seed)
    torch.set_num_threads(1)
    kw = dict(n_uavs=6, change_interval=15, mode="ctfde", max_steps=args.max_steps, seed=0)
    P, K = args.population, args.instances
    env = UAVPathfindingEnv(num_envs=P * K, **kw)
    d = env.observation_spec["agents", "observation"].shape[-1]
    train_seeds = [50_000 + k for k in range(K)] * P  # candidate-major: env e = p K + k
    mean, std = torch.zeros(3 * d + 3), torch.full((3 * d + 3,), args.sigma)
    history, t0 = [], time.perf_counter()
    for g in range(args.generations):
        cand = mean + std * torch.randn(P, mean.numel())
        cand[0] = mean  # the current mean is always scored
        if args.resample:
            train_seeds = [50_000 + g * K + k for k in range(K)] * P
        params = cand.repeat_interleave(K, 0)
        policy = LinearResidual(params[:, : 3 * d].reshape(-1, 3, d), params[:, 3 * d:], args.scale)
        ret, col = fly(env, policy, train_seeds)
        score = (ret - COLLISION_PENALTY * col).reshape(P, K).mean(1)
        elite = cand[score.argsort(descending=True)[: args.elite]]
        mean, std = elite.mean(0), elite.std(0).clamp(min=0.02)
        history.append({"generation": g, "mean_score": float(score[0]), "best": float(score.max()),
                        "median": float(score.median())})
        print(f"gen {g}: mean-candidate {score[0]:.2f}, best {score.max():.2f}, median {score.median():.2f} "
              f"({time.perf_counter() - t0:.0f} s)", flush=True)
    held = list(range(10_000, 10_100))
    ref = UAVPathfindingEnv(num_envs=len(held), **kw)
    base = _fly(ref, FixedIFDSPolicy(action=TUNED), held)
    final = mean.expand(len(held), -1)
    got = _fly(ref, LinearResidual(final[:, : 3 * d].reshape(-1, 3, d), final[:, 3 * d:], args.scale), held,
               record_actions=True)
    train_base, _ = fly(UAVPathfindingEnv(num_envs=K, **kw), FixedIFDSPolicy(action=TUNED), train_seeds[:K])
    diff = got["return"] - base["return"]
    out = {"commit": source_commit(), "args": {k: str(v) for k, v in vars(args).items()}, "history": history,
           "tuned_train_return": float(train_base.mean()),
           "heldout": {"tuned": ci95(base["return"]), "policy": ci95(got["return"]), "paired": ci95(diff),
                       "paired_relative": float(diff.mean() / abs(base["return"].mean())),
                       "tuned_collisions": float(base["collisions"].mean()),
                       "policy_collisions": float(got["collisions"].mean()),
                       "policy_success": float(got["success"].mean()),
                       "action_std": got["action_std"], "action_mean": got["action_mean"],
                       "near_bound": got["near_bound"]},
           "params": {"weight": mean[: 3 * d].reshape(3, d).tolist(), "bias": mean[3 * d:].tolist(),
                      "scale": args.scale, "center": list(TUNED)},
           "wall_s": time.perf_counter() - t0}
    print(f"held-out: tuned {base['return'].mean():.2f}, searched {got['return'].mean():.2f} (paired "
          f"{diff.mean():+.2f} ± {out['heldout']['paired']['ci95']:.2f}), Co {got['collisions'].mean():.2f}, "
          f"success {got['success'].mean():.2f}, action std / box {got['action_std']}, near a bound "
          f"{got['near_bound']:.2f}; tuned on the training instances {train_base.mean():.2f}", flush=True)
    args.out.write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
