"""Probe of issue 12: the actor's gradient through the world model (SVG(1)-style), not the critic's alone.

CTFDE-MPC's actor loss becomes ``-(R_mu(z, pi(z)) + gamma Q(z', pi(z')))`` with ``z' = O_lambda(z, pi(z))``
(world model and critic frozen for this loss), so the action's effect on the next reward comes
from the learned reward model. Trains with examples/ctfde_mpc.py's config + overrides, then flies
the selected and the final actor on the 100 held-out instances paired against the tuned constant.

    python benchmarks/model_actor_probe.py OUT_DIR [hydra overrides...]
"""
import json
import sys
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf
from tensordict import TensorDict
from torch.func import functional_call

import torchrl_ctfde.training.trainer as trainer
from torchrl_ctfde.config import register_configs
from torchrl_ctfde.envs import UAVPathfindingEnv
from torchrl_ctfde.evaluation import load_actor_checkpoint
from torchrl_ctfde.evaluation.instances import InstanceSpec
from torchrl_ctfde.modules.world_model import world_model_keys
from torchrl_ctfde.objectives import MultiStepDDPGLoss
from torchrl_ctfde.planners import FixedIFDSPolicy
from torchrl_ctfde.training import CONF_DIR, train

sys.path.insert(0, str(Path(__file__).resolve().parent))
from learning import _fly, ci95  # noqa: E402

GAMMA = 0.99


def model_loss_actor(self, tensordict):
    estimator = self.value_estimator
    wm = getattr(estimator, "world_model", None)
    if wm is None:  # TD(0) phase: the stock actor loss
        return _stock(self, tensordict)
    obs_key, act_key, next_obs_key, rew_key = world_model_keys(wm)
    frozen = {k: v.detach() for k, v in wm.named_parameters()}
    td = tensordict.select(*self.actor_in_keys, strict=False).detach()
    with self.actor_network_params.to_module(self.actor_network, preserve_module_state=False):
        td = self.actor_network(td)
        pred = functional_call(wm, frozen, (TensorDict({obs_key: td.get(obs_key), act_key: td.get(act_key)},
                                                        td.batch_size),))
        td1 = TensorDict({obs_key: pred.get(next_obs_key)}, td.batch_size)
        td1 = self.actor_network(td1)
    with self._cached_detached_value_params.to_module(self.value_network, preserve_module_state=False):
        q1 = self.value_network(td1).get(self.tensor_keys.state_action_value)
    r0 = pred.get(rew_key)
    loss = -(r0 + GAMMA * q1).squeeze(-1)
    return self._reduce_loss(loss, tensordict=tensordict, weights=None), {}


_stock = MultiStepDDPGLoss.loss_actor


def main(argv) -> None:
    out = Path(argv[0])
    MultiStepDDPGLoss.loss_actor = model_loss_actor
    residual = None
    if argv[1].startswith("residual="):  # the actor of residual_probe.py around the tuned constant
        import torchrl_ctfde.training.builders as builders
        from residual_probe import make_actor, residual_actor

        residual = float(argv[1].split("=")[1])
        builders.make_actor = lambda *a, **k: residual_actor(make_actor(*a, **k), residual)
        trainer._evaluate_file = lambda *a, **k: {}
        argv = [argv[0], *argv[2:]]
    register_configs()
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = OmegaConf.to_object(compose("ctfde_mpc", overrides=["logger.progress=false", *argv[1:]]))
    torch.set_num_threads(1)
    train(cfg, out / "seed_0", seed=cfg.seed)
    seeds = list(range(10000, 10100))
    spec = InstanceSpec(n_uavs=6, change_interval=15, seed=0, max_steps=cfg.env.max_steps)
    ref = UAVPathfindingEnv(num_envs=len(seeds), n_uavs=6, change_interval=15, mode="ctfde",
                            max_steps=cfg.env.max_steps, seed=0)
    base = _fly(ref, FixedIFDSPolicy(action=(0.825, 3.0, 3.0)), seeds)["return"]
    report = {"residual_scale": residual, "overrides": argv[1:], "tuned": float(base.mean())}
    for name in ("actor.pt", "actor_final.pt"):
        if residual is None:
            m = load_actor_checkpoint(out / "seed_0" / name)
            policy = m.policy
        else:
            from residual_probe import make_actor, read_actor_file, residual_actor
            from torchrl_ctfde.evaluation import PolicyMethod

            state, pspec = read_actor_file(out / "seed_0" / name)
            policy = residual_actor(make_actor(pspec.observation_dim, num_cells=pspec.num_cells), residual)
            policy.load_state_dict(state)
            m = PolicyMethod(policy, name, spec=pspec)
        got = _fly(m.make_env(spec, num_envs=len(seeds)), policy, seeds, record_actions=True)
        diff = got["return"] - base
        report[name] = {"return": float(got["return"].mean()), "paired_vs_tuned": ci95(diff),
                        "success": float(got["success"].mean()), "collisions": float(got["collisions"].mean()),
                        "action_std": got["action_std"], "action_mean": got["action_mean"],
                        "near_bound": got["near_bound"]}
        print(name, json.dumps(report[name]), flush=True)
    (out / "heldout.json").write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main(sys.argv[1:])
