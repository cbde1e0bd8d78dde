"""Probe of issue 12: the actor's gradient through the world model (SVG(1)-style), not the critic's alone.

CTFDE-MPC's actor loss becomes ``-(R_mu(z, pi(z)) + gamma Q(z', pi(z')))`` with ``z' = O_lambda(z, pi(z))``
(world model and critic frozen for this loss), so the action's effect on the next reward comes
from the learned reward model. Trains with examples/ctfde_mpc.py's config + overrides, then flies
the selected and the final actor on the 100 held-out instances paired against the tuned constant.

    python benchmarks/model_actor_probe.py OUT_DIR [hydra overrides...]
"""
import sys
from pathlib import Path

import torch
from tensordict import TensorDict
from torch.func import functional_call

from torchrl_ctfde.modules.world_model import world_model_keys
from torchrl_ctfde.objectives import MultiStepDDPGLoss
from torchrl_ctfde.training import load_train_config, train

sys.path.insert(0, str(Path(__file__).resolve().parent))
from residual_probe import _load, heldout_report, residual_overrides  # noqa: E402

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
    residual, extra = None, []
    if argv[1].startswith("residual="):  # the residual actor of residual_probe.py around the tuned constant
        residual = float(argv[1].split("=")[1])
        extra = residual_overrides(residual)
        argv = [argv[0], *argv[2:]]
    cfg = load_train_config("logger.progress=false", *extra, *argv[1:])
    torch.set_num_threads(1)
    train(cfg, out / "seed_0", seed=cfg.seed)
    load = lambda name: _load(out / "seed_0" / name)  # noqa: E731
    heldout_report(out, cfg, load, {"residual_scale": residual, "overrides": argv[1:]})

if __name__ == "__main__":
    main(sys.argv[1:])
