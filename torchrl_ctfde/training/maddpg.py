"""The paper's MADDPG family (Algorithm 2): CTPDE, CTFDE, CTFDE-MPC and Dec-DDPG, as a loop on the run harness.

One iteration: collect ``collector.frames_per_batch`` frames with the exploring policy, extend the
replay buffer, then ``optim.updates_per_iteration`` times sample a batch, update the critic (eq. 1,
or eq. 19 with the targets of eq. 20), the actor (eq. 2) and, for CTFDE-MPC, the world model
(eq. 21), and soft-update the targets.
"""
from __future__ import annotations

import math
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch
from omegaconf import OmegaConf

from torchrl_ctfde import stopping
from torchrl_ctfde.config import TrainConfig
from torchrl_ctfde.modules.actor_critic import start_actor_at
from torchrl_ctfde.training.algorithm import TrainingAlgorithm
from torchrl_ctfde.training.builders import Components, build_collector, build_components, build_env

__all__ = ["MADDPGTraining", "episode_stats", "gradient_updates"]


def episode_stats(batch) -> Dict[str, float]:
    """Mean return, success, collisions and path length of the episodes that end in a collected ``batch``."""
    done = batch.get(("next", "done"))[..., 0]
    if not bool(done.any()):
        return {}
    nxt = batch.get("next")
    info = nxt.get(("agents", "info"))
    return {
        "train/episode_return": nxt.get(("agents", "episode_reward"))[done].mean().item(),
        "train/success": nxt.get("terminated")[done].float().mean().item(),
        "train/collisions": info.get("collisions")[done].sum(-2).float().mean().item(),
        "train/path_length": info.get("path_length")[done].mean().item(),
        "train/episodes": float(done.sum().item()),
    }


def gradient_updates(cfg: TrainConfig, parts: Components, train_actor: bool = True, should_stop=None) -> Dict[str, float]:
    """``optim.updates_per_iteration`` gradient steps; returns the mean of the logged losses.

    With ``train_actor=False`` (the first ``optim.actor_delay_frames`` frames) only the critic (and
    the world model) learn: the actor follows the critic's gradient once that has seen some data.
    ``should_stop`` (a callable) is polled after each gradient step; when it returns something
    other than ``None`` the remaining steps are skipped (a signal's safe point).
    """
    opt = cfg.optim
    logs: Dict[str, List[float]] = {}
    for step in range(opt.updates_per_iteration):
        sample = parts.buffer.sample()
        actor_step = train_actor and step % opt.policy_delay == 0
        # the critic's targets (and F, hence N) come from the world model before it has learned
        # from this batch: F measures the model on data it has not been fitted to
        out = parts.loss(sample)
        loss_actor = out["loss_actor"]
        loss_value = out["loss_value"] if "loss_value" in out.keys() else out["loss_qvalue"]  # DDPG / TD3
        if opt.preactivation_penalty > 0:
            head = parts.actor[0]  # the MLP before the TanhModule
            pre = head(sample.select(*head.in_keys)).get(head.out_keys[0])
            square = pre.pow(2).mean()
            loss_actor = loss_actor + opt.preactivation_penalty * square
            logs.setdefault("loss/actor_preactivation_sq", []).append(square.item())
        (loss_actor + loss_value if actor_step else loss_value).backward()
        for optim in (parts.actor_optim, parts.critic_optim) if actor_step else (parts.critic_optim,):
            params = [p for g in optim.param_groups for p in g["params"]]
            torch.nn.utils.clip_grad_norm_(params, opt.max_grad_norm)
            optim.step()
            optim.zero_grad(set_to_none=True)
        parts.target_updater.step()
        if parts.world_model is not None:
            wm = parts.world_model_loss(sample)
            (wm["loss_observation"] + wm["loss_reward"]).backward()
            torch.nn.utils.clip_grad_norm_(parts.world_model.parameters(), opt.max_grad_norm)
            parts.world_model_optim.step()
            parts.world_model_optim.zero_grad(set_to_none=True)
            logs.setdefault("loss/world_model_observation", []).append(wm["loss_observation"].item())
            logs.setdefault("loss/world_model_reward", []).append(wm["loss_reward"].item())
            logs.setdefault("train/model_error", []).append(wm["model_error"].item())
        logs.setdefault("loss/actor", []).append(out["loss_actor"].item())
        logs.setdefault("loss/value", []).append(loss_value.item())
        if parts.world_model is not None:  # 1 while the targets are still TD(0)
            n = float(out["horizon_mean"]) if "horizon_mean" in out.keys() else 1.0
            logs.setdefault("train/horizon_mean", []).append(n)
        if should_stop is not None and should_stop() is not None:
            break
    return {k: float(np.mean(v)) for k, v in logs.items()}


class MADDPGTraining(TrainingAlgorithm):
    """The MADDPG variants of ``algo.trainer="maddpg"``: TorchRL's collector, replay buffer and DDPG-family loss.

    A signal during collection keeps the batch (buffer, frames, logs) and skips its updates; one
    during the updates skips the rest of them (:func:`gradient_updates`).

    Args:
        cfg: the run's config.
        seed: the training env's seed (collector workers: ``seed + 1000 w``).
        actor_center: a residual actor's center (``model.actor_center`` or the run's tuned constant).
        start_action: with ``model.actor_init="tuned"``, the constant the actor starts at.
    """

    def __init__(self, cfg: TrainConfig, seed: int, actor_center: Optional[Sequence[float]] = None,
                 start_action: Optional[Sequence[float]] = None):
        self.cfg, self.seed = cfg, seed
        self.env = build_env(cfg.env, cfg.algo, seed=seed)
        self.envs = [self.env]
        self.parts = build_components(cfg, self.env, actor_center=actor_center)
        self.actor = self.parts.actor
        if start_action is not None:
            start_actor_at(self.actor, list(start_action))
        self._collector = self._batches = None
        self._left = 0

    def start(self, frames: int) -> None:
        col = self.cfg.collector
        remaining = col.total_frames - frames
        self._left = math.ceil(remaining / col.frames_per_batch) if remaining >= col.frames_per_batch else 0
        if not self._left:
            return
        cfg = self.cfg
        if frames:  # the random warm-up frames already collected are not collected again
            cfg = OmegaConf.to_object(OmegaConf.structured(cfg))
            cfg.collector.init_random_frames = max(0, col.init_random_frames - frames)
        self._collector = build_collector(cfg, self.env, self.parts.policy, remaining, self.seed)
        self._batches = iter(self._collector)

    def iterations_left(self, frames: int, iteration: int) -> bool:
        return self._left > 0

    def iteration(self, frames: int) -> Tuple[int, Dict[str, float]]:
        cfg, parts = self.cfg, self.parts
        batch = next(self._batches)
        self._left -= 1
        n = batch.numel()
        frames += n
        parts.buffer.extend(batch.reshape(-1))
        stats = episode_stats(batch)
        if frames > cfg.collector.init_random_frames and stopping.requested() is None:
            if frames >= cfg.algo.model_warmup_frames:
                parts.use_model_targets()
            stats.update(gradient_updates(cfg, parts, train_actor=frames > cfg.optim.actor_delay_frames,
                                          should_stop=stopping.requested))
            parts.exploration.step(n)
            if cfg.collector.kind in ("multi", "ray"):
                self._collector.update_policy_weights_()
        stats["train/sigma"] = float(parts.exploration.sigma)
        return n, stats

    def progress(self, frames: int, iteration: int) -> Tuple[int, int]:
        return frames, self.cfg.collector.total_frames

    def postfix(self, stats: Dict[str, float]) -> Dict[str, str]:
        return {k.split("/")[-1]: f"{v:.3g}" for k, v in stats.items() if k in ("train/episode_return", "loss/value")}

    def state_dict(self) -> dict:
        return self.parts.state_dict()

    def load_state_dict(self, state: dict) -> None:
        self.parts.load_state_dict(state)

    def close(self) -> None:
        if self._collector is not None:
            self._collector.shutdown()
            self._collector = self._batches = None
