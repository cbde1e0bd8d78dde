"""Probe of issue 12: a residual actor around the tuned constant, trained by the library's trainer.

The actor is ``a = clamp(a0 + r tanh(h(z)), 0.1, 3.0)`` with ``a0`` the tuned constant
``(0.825, 3, 3)`` and ``h`` the usual actor MLP (the library's ``model.actor_head=residual``; its
small output layer makes the untrained actor fly ``a0``, the box bounds included, which a
``tanh`` over the whole box cannot);
``optim.preactivation_penalty`` becomes an L2 anchor of the residual to ``a0``. The run trains with
``examples/ctfde_mpc.py``'s config plus the overrides given, then flies the selected and the final
actor on the 100 held-out instances (seeds 10000-10099), paired against the tuned constant, and
writes ``<out>/heldout.json``. A measurement (benchmarks/README, issue 12).

    python benchmarks/residual_probe.py OUT_DIR R [hydra overrides...]
    python benchmarks/residual_probe.py /tmp/res 0.75 collector.total_frames=48000 \\
        optim.preactivation_penalty=0.01 optim.actor_lr=1e-4
"""
import json
import sys
from pathlib import Path

import torch

from torchrl_ctfde.envs import UAVPathfindingEnv
from torchrl_ctfde.evaluation import load_actor_checkpoint
from torchrl_ctfde.evaluation.instances import InstanceSpec
from torchrl_ctfde.planners import FixedIFDSPolicy
from torchrl_ctfde.training import load_train_config, train

sys.path.insert(0, str(Path(__file__).resolve().parent))
from learning import _fly, ci95  # noqa: E402

TUNED = (0.825, 3.0, 3.0)


def residual_overrides(scale: float) -> list:
    """The library's residual actor around the tuned constant (``model.actor_head=residual``)."""
    return ["model.actor_head=residual", f"model.actor_center=[{','.join(map(str, TUNED))}]",
            f"model.actor_residual_scale={scale}"]


def main(argv) -> None:
    out, scale = Path(argv[0]), float(argv[1])
    cfg = load_train_config("logger.progress=false", *residual_overrides(scale), *argv[2:])
    torch.set_num_threads(1)
    train(cfg, out / "seed_0", seed=cfg.seed)
    heldout_report(out, cfg, lambda name: _load(out / "seed_0" / name), {"residual_scale": scale, "overrides": argv[2:]})


def _load(path: Path):
    method = load_actor_checkpoint(path)
    return method.policy, method


def heldout_report(out: Path, cfg, load, report: dict) -> dict:
    """Flies ``load(name)``'s policy for ``actor.pt`` and ``actor_final.pt`` on the 100 held-out instances.

    Paired per instance against the tuned constant; writes ``<out>/heldout.json``.
    """
    seeds = list(range(10000, 10100))
    spec = InstanceSpec(n_uavs=6, change_interval=15, seed=0, max_steps=cfg.env.max_steps)
    ref = UAVPathfindingEnv(num_envs=len(seeds), n_uavs=6, change_interval=15, mode="ctfde",
                            max_steps=cfg.env.max_steps, seed=0)
    base = _fly(ref, FixedIFDSPolicy(action=TUNED), seeds)["return"]
    report["tuned"] = float(base.mean())
    for name in ("actor.pt", "actor_final.pt"):
        policy, method = load(name)
        got = _fly(method.make_env(spec, num_envs=len(seeds)), policy, seeds, record_actions=True)
        diff = got["return"] - base
        report[name] = {"return": float(got["return"].mean()), "paired_vs_tuned": ci95(diff),
                        "success": float(got["success"].mean()), "collisions": float(got["collisions"].mean()),
                        "action_std": got["action_std"], "action_mean": got["action_mean"],
                        "near_bound": got["near_bound"]}
        print(name, json.dumps(report[name]), flush=True)
    (out / "heldout.json").write_text(json.dumps(report, indent=2))
    return report

if __name__ == "__main__":
    main(sys.argv[1:])
