"""Planner-guided learning: the lookahead distilled into an actor by DAgger, as a loop on the run harness.

``algo=lookahead_distillation`` (settings: :class:`~torchrl_ctfde.config.DistillConfig`). One
iteration is one DAgger round (Ross et al., 2011, "A Reduction of Imitation Learning and
Structured Prediction to No-Regret Online Learning"):

1. ``distill.instances`` fresh seeded training-side instances of every swarm size in
   ``distill.sizes`` are flown, by the teacher in round 0 and by the current actor after;
2. every visited UAV-state is labelled with the teacher's action
   (:class:`~torchrl_ctfde.planners.LookaheadIFDSPolicy`: envs x UAVs x candidates in one batched
   call per step); states where the teacher's two best candidates tie carry no label
   (:func:`~torchrl_ctfde.objectives.teacher_labels`) and are not stored;
3. the labelled states join the aggregate (a TorchRL replay buffer over the rounds, one row per
   UAV-state, so states of every swarm size train the same per-UAV actor; past
   ``distill.buffer_size`` states the oldest are overwritten);
4. the actor is fitted by ``distill.epochs`` passes' worth of minibatches of the aggregate with
   :class:`~torchrl_ctfde.objectives.ActionDistillationLoss`.

The harness validates the actor after every round and keeps the best round's (validation
instances only), so a round that dips is not the one saved. A stop signal ends a round between
swarm sizes or gradient steps: the states labelled so far stay in the aggregate and the round
counts as flown.

With ``collector=ray`` the rollouts and the labelling run in TorchRL's
:class:`~torchrl.collectors.distributed.RayCollector` (:mod:`~torchrl_ctfde.training.ray_collection`):
one collector per swarm size, each of ``collector.num_workers`` Ray actors with ``env.num_envs /
num_workers`` envs of that size (``len(distill.sizes) x num_workers`` CPUs in all), flies the
labelling policy (the teacher in round 0, the current actor after, its weights pushed before each
round) for ``collector.frames_per_batch`` frames per round, from the workers' own seeds, the envs
resetting as their episodes end; the labelled states come back to the aggregate as above.
"""
from __future__ import annotations

import math
from typing import Dict, Optional, Sequence, Tuple

import torch
from omegaconf import OmegaConf
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import RandomSampler

from torchrl_ctfde import stopping
from torchrl_ctfde.config import EnvConfig, TrainConfig
from torchrl_ctfde.envs.episodes import episode_summary, reset_instances
from torchrl_ctfde.modules.actor_critic import start_actor_at
from torchrl_ctfde.objectives import ActionDistillationLoss, teacher_labels
from torchrl_ctfde.planners import LookaheadIFDSPolicy
from torchrl_ctfde.ray_runtime import ensure_ray, require_ray
from torchrl_ctfde.training.algorithm import TrainingAlgorithm
from torchrl_ctfde.training.builders import (
    buffer_state_dict,
    build_collector,
    build_env,
    load_buffer_state_dict,
    policy_spec,
)

__all__ = ["LabellingPolicy", "LookaheadDistillationTraining", "check_teacher"]

_TEACHER_KEYS = (("agents", "teacher_action"), ("agents", "teacher_weight"))


def check_teacher(teacher: LookaheadIFDSPolicy, env) -> None:
    """Refuses a teacher that plans in another scenario or mode than the env it labels."""
    base = getattr(env, "base_env", env)
    if teacher.scenario != base.scenario:
        diff = sorted(k for k in vars(base.scenario) if getattr(teacher.scenario, k) != getattr(base.scenario, k))
        raise ValueError(f"the teacher's scenario differs from the env's in {diff}: build the teacher with the "
                         f"env's scenario (LookaheadIFDSPolicy(env.scenario, ...)).")
    if teacher.mode != base.mode:
        raise ValueError(f"the teacher plans in mode {teacher.mode!r}, the env flies {base.mode!r}.")


class LabellingPolicy(TensorDictModuleBase):
    """Flies ``actor`` (or, without one, the teacher) and writes the teacher's label of every UAV-state.

    Writes ``("agents", "teacher_action")`` and ``("agents", "teacher_weight")``
    (:func:`~torchrl_ctfde.objectives.teacher_labels`) beside ``("agents", "action")``; without
    an actor, or while its ``teacher_flies`` buffer is set, the action flown is the label itself,
    the lookahead's own choice.

    Examples:
        >>> from torchrl_ctfde.envs import UAVPathfindingEnv
        >>> from torchrl_ctfde.planners import LookaheadIFDSPolicy
        >>> from torchrl_ctfde.training.lookahead_distillation import LabellingPolicy
        >>> env = UAVPathfindingEnv(num_envs=2, n_uavs=3, n_targets=2, mode="ctfde", seed=0)
        >>> td = LabellingPolicy(LookaheadIFDSPolicy(env.scenario, horizon=2))(env.reset())
        >>> bool((td["agents", "action"] == td["agents", "teacher_action"]).all())
        True
    """

    def __init__(self, teacher: LookaheadIFDSPolicy, actor: Optional[TensorDictModuleBase] = None,
                 tie_tolerance: float = 1e-4):
        super().__init__()
        self.teacher, self.actor, self.tie_tolerance = teacher, actor, tie_tolerance
        # a buffer, so that a collector's weight update carries it to its workers
        self.register_buffer("teacher_flies", torch.tensor(actor is None))
        self.in_keys = list(teacher.in_keys) + (list(actor.in_keys) if actor is not None else [])
        self.out_keys = [("agents", "action"), *_TEACHER_KEYS]

    @torch.no_grad()
    def forward(self, td: TensorDictBase) -> TensorDictBase:
        label, weight = teacher_labels(self.teacher.scores(td), self.teacher.actions, self.tie_tolerance)
        td.set(_TEACHER_KEYS[0], label)
        td.set(_TEACHER_KEYS[1], weight)
        if self.actor is None or bool(self.teacher_flies):
            return td.set(("agents", "action"), label)
        return self.actor(td)


class LookaheadDistillationTraining(TrainingAlgorithm):
    """DAgger rounds with the lookahead as teacher (module docstring) for ``algo.trainer="lookahead_distillation"``.

    Args:
        cfg: the run's config (``distill.*``).
        seed: the run's seed: round ``r`` flies instances ``distill.seed_base + 100000 seed + 1000 r`` on.
        actor_center, start_action: a residual actor's center and a start constant, as for MADDPG.
    """

    progress_unit = "round"
    checkpoint_every_iteration = True
    validate_every_iteration = True

    def __init__(self, cfg: TrainConfig, seed: int, actor_center: Optional[Sequence[float]] = None,
                 start_action: Optional[Sequence[float]] = None):
        self.cfg, self.seed = cfg, seed
        dc = cfg.distill
        self.dagger_envs = [
            build_env(self.size_env_config(n), cfg.algo, num_envs=dc.instances, seed=seed + i)
            for i, n in enumerate(dc.sizes)]
        self.envs = list(self.dagger_envs)
        self.teacher = LookaheadIFDSPolicy(cfg.env.scenario, mode=cfg.algo.env_mode, horizon=dc.horizon)
        for env in self.dagger_envs:
            check_teacher(self.teacher, env)
        self.actor = policy_spec(cfg.env, cfg.algo, cfg.model, actor_center).make_actor()
        if start_action is not None:
            start_actor_at(self.actor, list(start_action))
        self.loss = ActionDistillationLoss(self.actor)
        self.optim = torch.optim.Adam(self.actor.parameters(), lr=dc.lr)
        self.buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(dc.buffer_size), sampler=RandomSampler(),
                                             batch_size=dc.batch_size)
        self.round = 0
        self._collectors, self._owns_ray = [], False  # collector=ray: one RayCollector per size (start)

    def iterations_left(self, frames: int, iteration: int) -> bool:
        return self.round < self.cfg.distill.rounds

    def _store(self, step: TensorDictBase) -> int:
        """Keeps the labelled UAV-states of ``step`` (any batch shape), one row per UAV; returns their count."""
        keys = [*self.actor.in_keys, *_TEACHER_KEYS]
        step = step.select(*keys).reshape(-1)
        n = step.batch_size[0] * step.get(_TEACHER_KEYS[1]).shape[-1]
        rows = TensorDict({k: step.get(k).reshape(n, 1, *step.get(k).shape[2:]) for k in keys}, [n])
        rows = rows[rows.get(_TEACHER_KEYS[1])[:, 0] > 0]
        if rows.batch_size[0]:
            self.buffer.extend(rows)
        return int(rows.batch_size[0])

    def size_env_config(self, n: int) -> EnvConfig:
        """The run's scenario with ``n`` UAVs (and at most ``n`` targets): the env of one training size."""
        env = self.cfg.env
        return EnvConfig(**{**vars(env), "n_uavs": n, "n_targets": min(env.n_targets, n)})

    def _size_config(self, n: int) -> TrainConfig:
        cfg = OmegaConf.to_object(OmegaConf.structured(self.cfg))
        cfg.env = self.size_env_config(n)
        cfg.collector.init_random_frames = 0  # every frame is flown by the labelling policy
        return cfg

    def start(self, frames: int) -> None:
        col, dc = self.cfg.collector, self.cfg.distill
        if col.kind != "ray" or self.round >= dc.rounds:
            return
        self._owns_ray = ensure_ray(col.ray_address, col.ray_num_cpus, address_key="collector.ray_address",
                                    cpus_key="collector.ray_num_cpus")
        try:  # the harness closes a run only once it has started: a failed start cleans up here
            cpus = float(require_ray().cluster_resources().get("CPU", 0.0))
            if len(dc.sizes) * col.num_workers > cpus:
                raise ValueError(f"collector.num_workers x len(distill.sizes) must be at most the {cpus:g} CPUs of the "
                                 f"Ray cluster (one remote collector per CPU, num_workers per size), got "
                                 f"{col.num_workers} x {len(dc.sizes)}.")
            # one collector per size for the whole run; the flier's weights and its teacher_flies flag are
            # pushed to the workers before each round
            self._flier = LabellingPolicy(self.teacher, self.actor, dc.tie_tolerance)
            first = dc.seed_base + 100_000 * self.seed + 1000 * self.round
            total = col.frames_per_batch * (dc.rounds - self.round)
            for i, (n, env) in enumerate(zip(dc.sizes, self.dagger_envs)):
                collector = build_collector(self._size_config(n), env, self._flier, total, seed=first + 100 * i)
                self._collectors.append((collector, iter(collector)))
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        for collector, _ in self._collectors:
            collector.shutdown()
        self._collectors = []
        if self._owns_ray:
            require_ray().shutdown()
            self._owns_ray = False

    def _fly_on_ray(self) -> Tuple[int, int, int, list]:
        """``collector=ray``: one batch of ``collector.frames_per_batch`` frames per size from its RayCollector."""
        flown = labelled = visited = 0
        returns = []
        self._flier.teacher_flies.fill_(self.round == 0)
        for n, (collector, batches) in zip(self.cfg.distill.sizes, self._collectors):
            if stopping.requested() is not None:
                break
            collector.update_policy_weights_()
            batch = next(batches)
            flown += batch.numel()
            visited += batch.numel() * n
            labelled += self._store(batch)
            done = batch.get(("next", "done"))[..., 0]
            episode = batch.get(("next", "agents", "episode_reward"))[..., 0]  # [..., n]
            returns.append(float(episode[done].mean()) if bool(done.any()) else float("nan"))
        return flown, labelled, visited, returns

    def _fly(self, flier: LabellingPolicy) -> Tuple[int, int, int, list]:
        """One episode of fresh seeded instances per size, every visited UAV-state labelled."""
        dc = self.cfg.distill
        flown = labelled = visited = 0
        returns = []

        def keep(td, flying):
            nonlocal flown, labelled, visited
            flown += int(flying.sum())
            visited += int(flying.sum()) * td.get(_TEACHER_KEYS[1]).shape[-1]
            labelled += self._store(td[flying])

        first = dc.seed_base + 100_000 * self.seed + 1000 * self.round
        for env in self.dagger_envs:
            if stopping.requested() is not None:  # a signal's safe point: the states labelled so far are kept
                break
            seeds = list(range(first, first + dc.instances))
            with torch.no_grad():
                out = episode_summary(env, flier, tensordict=reset_instances(env, seeds), on_step=keep)
            returns.append(float(out["return"].mean()))
        return flown, labelled, visited, returns

    def iteration(self, frames: int) -> Tuple[int, Dict[str, float]]:
        dc = self.cfg.distill
        if self.cfg.collector.kind == "ray":
            flown, labelled, visited, returns = self._fly_on_ray()
        else:
            flier = LabellingPolicy(self.teacher, None if self.round == 0 else self.actor, dc.tie_tolerance)
            flown, labelled, visited, returns = self._fly(flier)
        updates = math.ceil(dc.epochs * len(self.buffer) / dc.batch_size)
        losses = []
        for _ in range(updates):
            if stopping.requested() is not None:
                break
            loss = self.loss(self.buffer.sample())["loss_distillation"]
            loss.backward()
            self.optim.step()
            self.optim.zero_grad(set_to_none=True)
            losses.append(loss.item())
        self.round += 1
        nan = float("nan")
        stats = {"train/episode_return": returns[0] if returns else nan,
                 "distill/loss": sum(losses) / len(losses) if losses else nan,
                 "distill/loss_last": losses[-1] if losses else nan,
                 "distill/labelled_fraction": labelled / max(visited, 1),
                 "distill/aggregate": float(len(self.buffer)), "distill/updates": float(len(losses))}
        for n, r in zip(dc.sizes[1:], returns[1:]):  # the sizes flown before a stop
            stats[f"train/episode_return_u{n}"] = r
        return flown, stats

    def progress(self, frames: int, iteration: int) -> Tuple[int, int]:
        return self.round, self.cfg.distill.rounds

    def postfix(self, stats: Dict[str, float]) -> Dict[str, str]:
        return {"loss": f"{stats['distill/loss']:.3g}", "states": f"{stats['distill/aggregate']:.0f}"}

    def state_dict(self) -> dict:
        return {"actor": self.actor.state_dict(), "optim": self.optim.state_dict(),
                "buffer": buffer_state_dict(self.buffer), "round": self.round}

    def load_state_dict(self, state: dict) -> None:
        self.actor.load_state_dict(state["actor"])
        self.optim.load_state_dict(state["optim"])
        load_buffer_state_dict(self.buffer, state["buffer"])
        self.round = int(state["round"])
