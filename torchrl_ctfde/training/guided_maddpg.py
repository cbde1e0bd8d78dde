"""Planner-guided MADDPG: the lookahead distilled by DAgger, then fine-tuned by MADDPG with Q-filtered cloning.

``algo=lookahead_guided_maddpg`` (settings: :class:`~torchrl_ctfde.config.DistillConfig` for the
first ``distill.rounds`` iterations, :class:`~torchrl_ctfde.config.FinetuneConfig` for the
``finetune.iterations`` after them):

1. **DAgger** rounds, exactly those of :mod:`~torchrl_ctfde.training.lookahead_distillation`,
   leave a distilled neighbour-set actor and the aggregate of teacher-labelled UAV-states.
2. **Fine-tuning.** Each iteration flies fresh training-side instances of every size in
   ``distill.sizes`` with the actor and Gaussian noise, keeps every UAV-transition of a UAV not yet
   home in a replay buffer, and takes gradient steps of

   * the **critic** ``Q(x^i, a^i)``, one network shared by the UAVs, with DDPG's target critic
     and, with ``algo.model_based``, the paper's multi-step targets
     (:class:`~torchrl_ctfde.objectives.MultiStepModelValueEstimator`, the adaptive ``N`` of
     eq. 23, a per-UAV :class:`~torchrl_ctfde.modules.ObservationRewardModel`);
   * after ``finetune.critic_warmup_iterations``, the **actor** on
     ``-Q(x, pi(x)) / |Q| + bc_coef * L_BC``: the critic's gradient normalised by the batch's
     mean ``|Q|`` (Fujimoto and Gu, 2021, "A Minimalist Approach to Offline Reinforcement
     Learning") plus the Q-filtered cloning loss of
     :class:`~torchrl_ctfde.objectives.ActionDistillationLoss` (Nair et al., 2018) on a batch of the
     DAgger aggregate: the actor is pulled toward the teacher only where the critic rates the
     teacher's action above its own.

The per-agent critic and a varying number of agents: ``x^i`` is the UAV's own observation, its
padded neighbour set (the ``k`` nearest UAVs within ``d_nei``, relative position and velocity,
presence flag) and its path-length share, flattened
(:func:`~torchrl_ctfde.modules.flatten_neighbour_set_input`). The other UAVs enter the critic
through that set, as they enter the actor, so one critic, one world model and one actor serve every
swarm size, and a transition is one UAV's (a row with one agent). The neighbours' actions are not
inputs: under the shared policy they are functions of the neighbours' states, which the set holds.

The harness validates after every iteration and keeps the best actor on its validation instances,
the distilled one included, so the fine-tuning's saved actor is never worse than the distilled
actor there. A finished ``algo=lookahead_distillation`` run directory resumed with
``algo=lookahead_guided_maddpg`` fine-tunes its distilled actor (its rounds are not flown again).
With ``collector=ray`` the DAgger rounds fly on Ray (as in the parent); the fine-tuning's
episodes fly in the training process.
"""
from __future__ import annotations

from typing import Dict, Optional, Sequence, Tuple

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictSequential
from torchrl.data import Bounded, LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import RandomSampler
from torchrl.modules import AdditiveGaussianModule
from torchrl.objectives import SoftUpdate, ValueEstimators

from torchrl_ctfde import stopping
from torchrl_ctfde.config import TrainConfig
from torchrl_ctfde.envs.episodes import episode_summary, reset_instances
from torchrl_ctfde.envs.uav_env import ACTION_HIGH, ACTION_LOW
from torchrl_ctfde.modules import ObservationRewardModel, flatten_neighbour_set_input, make_critic
from torchrl_ctfde.objectives import (
    ActionDistillationLoss,
    AdaptiveHorizon,
    MultiStepDDPGLoss,
    MultiStepModelValueEstimator,
    ObservationRewardModelLoss,
)
from torchrl_ctfde.training.builders import buffer_state_dict, build_env, load_buffer_state_dict
from torchrl_ctfde.training.lookahead_distillation import LookaheadDistillationTraining

__all__ = ["LookaheadGuidedMADDPGTraining", "uav_transitions"]

#: The flattened per-UAV input of the critic, the world model and the actor's view in the losses.
INPUT_KEY = ("agents", "policy_input")
_AGENT_KEYS = dict(state_action_value=("agents", "state_action_value"), reward=("agents", "reward"),
                   done=("agents", "done"), terminated=("agents", "terminated"))


def _flat_input(agents: TensorDictBase) -> torch.Tensor:
    return flatten_neighbour_set_input(agents.get("observation"), agents.get("neighbour_set"),
                                       agents.get("path_share"))


def uav_transitions(td: TensorDictBase, flying: torch.Tensor) -> TensorDict:
    """The transitions of a stepped ``[E]`` tensordict as one row per UAV, ``[m, 1, ...]``.

    Keeps the UAVs of the envs still ``flying`` that were not home at the state the step starts
    from (a UAV parked on its goal has nothing left to learn); each row holds the flattened input
    (:func:`~torchrl_ctfde.modules.flatten_neighbour_set_input`) and the action, and under
    ``"next"`` the next input, the UAV's reward and its ``done`` / ``terminated`` flags.

    Examples:
        >>> from torchrl_ctfde.training import build_env, load_train_config
        >>> from torchrl_ctfde.planners import FixedIFDSPolicy
        >>> cfg = load_train_config("algo=lookahead_guided_maddpg")
        >>> env = build_env(cfg.env, cfg.algo, num_envs=2, seed=0)
        >>> td = env.step(FixedIFDSPolicy()(env.reset()))
        >>> rows = uav_transitions(td, flying=torch.ones(2, dtype=torch.bool))
        >>> rows.batch_size, rows["agents", "policy_input"].shape
        (torch.Size([12]), torch.Size([12, 1, 94]))
    """
    agents, nxt = td.get("agents"), td.get(("next", "agents"))
    keep = flying.unsqueeze(-1) & ~agents.get(("info", "reached"))[..., 0]  # [E, n]
    columns = {
        INPUT_KEY: _flat_input(agents),
        ("agents", "action"): agents.get("action"),
        ("next", *INPUT_KEY): _flat_input(nxt),
        ("next", "agents", "reward"): nxt.get("reward"),
        ("next", "agents", "done"): nxt.get("done"),
        ("next", "agents", "terminated"): nxt.get("terminated"),
    }
    m = int(keep.sum())
    return TensorDict({k: v[keep].unsqueeze(1) for k, v in columns.items()}, batch_size=[m])  # one agent per row


class LookaheadGuidedMADDPGTraining(LookaheadDistillationTraining):
    """DAgger rounds, then MADDPG fine-tuning with Q-filtered cloning (module docstring), ``algo.trainer="lookahead_guided_maddpg"``.

    Args:
        cfg: the run's config (``distill.*``, ``finetune.*``; ``algo.model_based``: multi-step targets).
        seed: the run's seed (DAgger's instances as in the parent; fine-tuning iteration ``j`` flies
            instances ``finetune.seed_base + 100000 seed + 1000 j`` on).
        actor_center, start_action: as for :class:`LookaheadDistillationTraining`.
    """

    progress_unit = "iteration"

    def __init__(self, cfg: TrainConfig, seed: int, actor_center: Optional[Sequence[float]] = None,
                 start_action: Optional[Sequence[float]] = None):
        super().__init__(cfg, seed, actor_center, start_action)
        ft, algo = cfg.finetune, cfg.algo
        self.flight_envs = [
            build_env(self.size_env_config(n), algo, num_envs=ft.instances, seed=seed + 500 + i)
            for i, n in enumerate(cfg.distill.sizes)]
        self.envs = [*self.dagger_envs, *self.flight_envs]  # every generator is checkpointed
        flat_actor = self.actor.flat_view(INPUT_KEY)
        width = flat_actor.module[0].module.in_features
        self.critic = make_critic(width, 1, centralised=False, num_cells=ft.critic_cells, observation_key=INPUT_KEY)
        self.rl_loss = MultiStepDDPGLoss(actor_network=flat_actor, value_network=self.critic, delay_value=True,
                                         delay_actor=False)
        self.rl_loss.set_keys(**_AGENT_KEYS)
        self.world_model = self.world_model_loss = self.world_model_optim = None
        if algo.model_based:
            self.world_model = ObservationRewardModel(1, width, 3, num_cells=tuple(ft.world_model_cells),
                                                      observation_key=INPUT_KEY,
                                                      next_observation_key=("next", *INPUT_KEY))
            self.world_model_loss = ObservationRewardModelLoss(self.world_model, eps1=algo.eps1)
            self.world_model_loss.set_keys(observation=INPUT_KEY)
            self.world_model_optim = torch.optim.Adam(self.world_model.parameters(), lr=ft.world_model_lr)
            horizon = (AdaptiveHorizon(n_base=algo.n_base, n_max=algo.n_max, eps1=algo.eps1, eps2=algo.eps2)
                       if algo.horizon is None else int(algo.horizon))
            estimator = MultiStepModelValueEstimator(gamma=algo.gamma, value_network=self.rl_loss.actor_critic,
                                                     world_model=self.world_model, horizon=horizon)
            estimator.set_keys(observation=INPUT_KEY)
            self.rl_loss.make_value_estimator(estimator)
        else:
            self.rl_loss.make_value_estimator(ValueEstimators.TD0, gamma=algo.gamma)
        self.target_updater = SoftUpdate(self.rl_loss, tau=algo.tau)
        self.bc_loss = ActionDistillationLoss(flat_actor, value_network=self.critic)
        self.actor_optim = torch.optim.Adam(self.actor.parameters(), lr=ft.actor_lr)
        self.critic_optim = torch.optim.Adam(self.rl_loss.value_network_params.flatten_keys().values(),
                                             lr=ft.critic_lr)
        self.transitions = TensorDictReplayBuffer(storage=LazyTensorStorage(ft.buffer_size), sampler=RandomSampler(),
                                                  batch_size=ft.batch_size)
        # sigma_init = sigma_end: a fixed noise level; the box spec broadcasts over envs and UAVs
        self.exploration = AdditiveGaussianModule(
            spec=Bounded(ACTION_LOW, ACTION_HIGH, shape=(3,)), sigma_init=ft.sigma, sigma_end=ft.sigma,
            annealing_num_steps=1, action_key=("agents", "action"))
        self.finetuned = 0

    def iterations_left(self, frames: int, iteration: int) -> bool:
        return super().iterations_left(frames, iteration) or self.finetuned < self.cfg.finetune.iterations

    def progress(self, frames: int, iteration: int) -> Tuple[int, int]:
        return self.round + self.finetuned, self.cfg.distill.rounds + self.cfg.finetune.iterations

    def postfix(self, stats: Dict[str, float]) -> Dict[str, str]:
        if "finetune/loss_value" not in stats:
            return super().postfix(stats)
        return {k.split("/")[-1]: f"{stats[k]:.3g}" for k in ("finetune/loss_value", "finetune/q_filter_fraction")
                if k in stats}

    def iteration(self, frames: int) -> Tuple[int, Dict[str, float]]:
        if self.round < self.cfg.distill.rounds:
            return super().iteration(frames)
        return self._finetune_iteration()

    def _fly_exploring(self) -> Tuple[int, list]:
        """One episode of fresh instances per size with the exploring actor, its transitions kept."""
        ft = self.cfg.finetune
        policy = TensorDictSequential(self.actor, self.exploration)
        flown, returns = 0, []

        def keep(td, flying):
            nonlocal flown
            flown += int(flying.sum())
            rows = uav_transitions(td, flying)
            if rows.batch_size[0]:
                self.transitions.extend(rows)

        first = ft.seed_base + 100_000 * self.seed + 1000 * self.finetuned
        for env in self.flight_envs:
            if stopping.requested() is not None:
                break
            with torch.no_grad():
                out = episode_summary(env, policy, tensordict=reset_instances(env, range(first, first + ft.instances)),
                                      on_step=keep)
            returns.append(float(out["return"].mean()))
        return flown, returns

    def _cloning_batch(self) -> TensorDict:
        """A batch of the DAgger aggregate with the flattened input the loss's actor view reads."""
        rows = self.buffer.sample()
        return TensorDict({INPUT_KEY: _flat_input(rows.get("agents")),
                           ("agents", "teacher_action"): rows.get(("agents", "teacher_action")),
                           ("agents", "teacher_weight"): rows.get(("agents", "teacher_weight"))}, rows.batch_size)

    def _step(self, params, optim) -> None:
        torch.nn.utils.clip_grad_norm_(params, self.cfg.optim.max_grad_norm)
        optim.step()
        optim.zero_grad(set_to_none=True)

    def _finetune_iteration(self) -> Tuple[int, Dict[str, float]]:
        ft = self.cfg.finetune
        flown, returns = self._fly_exploring()
        train_actor = self.finetuned >= ft.critic_warmup_iterations
        logs: Dict[str, list] = {}
        critic_params = list(self.rl_loss.value_network_params.flatten_keys().values())
        for _ in range(ft.updates_per_iteration if len(self.transitions) else 0):
            if stopping.requested() is not None:
                break
            sample = self.transitions.sample()
            out = self.rl_loss(sample)
            loss = out["loss_value"]
            if train_actor:
                # the critic's gradient on the actor, on a scale free of the return's
                loss = loss + out["loss_actor"] / out["loss_actor"].detach().abs().clamp_min(1e-6)
                if len(self.buffer):
                    bc = self.bc_loss(self._cloning_batch())
                    loss = loss + ft.bc_coef * bc["loss_distillation"]
                    logs.setdefault("finetune/loss_cloning", []).append(bc["loss_distillation"].item())
                    logs.setdefault("finetune/q_filter_fraction", []).append(bc["q_filter_fraction"].item())
            loss.backward()  # one backward: the actor's term reads the critic before its step
            self._step(critic_params, self.critic_optim)
            if train_actor:
                self._step(list(self.actor.parameters()), self.actor_optim)
            else:
                self.actor_optim.zero_grad(set_to_none=True)
            self.target_updater.step()
            if self.world_model is not None:
                wm = self.world_model_loss(sample)
                (wm["loss_observation"] + wm["loss_reward"]).backward()
                self._step(list(self.world_model.parameters()), self.world_model_optim)
                logs.setdefault("train/model_error", []).append(wm["model_error"].item())
                logs.setdefault("train/horizon_mean", []).append(
                    float(out["horizon_mean"]) if "horizon_mean" in out.keys() else 1.0)
            logs.setdefault("finetune/loss_value", []).append(out["loss_value"].item())
            logs.setdefault("finetune/loss_actor", []).append(out["loss_actor"].item())
        self.finetuned += 1
        stats = {k: float(np.mean(v)) for k, v in logs.items()}
        stats["train/episode_return"] = returns[0] if returns else float("nan")
        stats["finetune/transitions"] = float(len(self.transitions))
        stats["finetune/actor_trained"] = float(train_actor)
        for n, r in zip(self.cfg.distill.sizes[1:], returns[1:]):
            stats[f"train/episode_return_u{n}"] = r
        return flown, stats

    def state_dict(self) -> dict:
        state = super().state_dict()
        state["finetune"] = {
            "loss": self.rl_loss.state_dict(), "actor_optim": self.actor_optim.state_dict(),
            "critic_optim": self.critic_optim.state_dict(), "transitions": buffer_state_dict(self.transitions),
            "iteration": self.finetuned,
        }
        if self.world_model is not None:
            state["finetune"].update(world_model=self.world_model.state_dict(),
                                     world_model_optim=self.world_model_optim.state_dict())
        return state

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        ft = state.get("finetune")
        if ft is None:  # a lookahead_distillation run resumed as this one: fine-tuning starts from its actor
            return
        self.rl_loss.load_state_dict(ft["loss"])
        self.actor_optim.load_state_dict(ft["actor_optim"])
        self.critic_optim.load_state_dict(ft["critic_optim"])
        load_buffer_state_dict(self.transitions, ft["transitions"])
        self.finetuned = int(ft["iteration"])
        if self.world_model is not None:
            self.world_model.load_state_dict(ft["world_model"])
            self.world_model_optim.load_state_dict(ft["world_model_optim"])
