"""The actor's parameters searched by the cross-entropy method, optionally with the critic's gradient (CEM-RL).

``search=cem`` (:class:`~torchrl_ctfde.config.SearchConfig`) replaces the collector loop of
:func:`~torchrl_ctfde.training.train` with the loop of CEM-RL (Pourchot and Sigaud, 2019, "CEM-RL:
Combining evolutionary and gradient-based methods for policy search"); with the default
``search.gradient_fraction=0`` it is the plain cross-entropy method. Each generation:

1. ``population`` actors are drawn from a diagonal Gaussian over the actor's parameters (the
   first is its mean ``mu``; with ``search.mirrored`` the others in mirrored pairs);
2. from generation ``gradient_after`` on, ``gradient_fraction`` of the others take
   ``gradient_steps`` Adam steps of the variant's actor loss (``-Q^i(z, pi(z^i))``, MADDPG's
   action gradient, on replayed states);
3. every actor flies ``instances`` fresh seeded training-side instances, all of them in one
   batched env (:class:`PopulationActor`), scored by return per UAV minus
   ``search.collision_penalty`` (2) per collision;
4. the Gaussian is refitted to the ``elite`` best (equal weights, or CMA-ES's log weights with
   ``search.weights=log``), its std floored at ``sigma_min``;
5. a share ``store_fraction`` of the flown transitions goes to the replay buffer, and the critic
   (and, for CTFDE-MPC, the world model with its multi-step targets) take
   ``optim.updates_per_iteration`` updates with ``mu`` as the target policy.

With ``gradient_fraction=0`` this is the plain cross-entropy method: no critic reads the
transitions, so none is trained and nothing is stored.

Validation every ``logger.eval_every`` generations selects the saved ``mu`` (``actor.pt``), as in
gradient training; checkpoints, CSV scalars, plots and the clean stop on SIGTERM / Ctrl-C are the
trainer's. The search counts every env step it flies: a generation flies ``population x
instances`` episodes, far more env steps than a gradient run's budget, cheap on this env (one
batched env) but not comparable in sample efficiency.
"""
from __future__ import annotations

import math
import random
import time
from pathlib import Path
from typing import Dict

import numpy as np
import torch
from omegaconf import OmegaConf
from tensordict.nn import TensorDictModuleBase
from torch.func import functional_call, vmap
from torchrl.record.loggers.csv import CSVLogger

from torchrl_ctfde import stopping
from torchrl_ctfde.config import TrainConfig
from torchrl_ctfde.evaluation import episode_summary, reset_instances
from torchrl_ctfde.training import trainer
from torchrl_ctfde.training.builders import build_components, build_env

__all__ = ["PopulationActor", "cem_refit", "recombination_weights", "sample_population", "train_search"]


class PopulationActor(TensorDictModuleBase):
    """Flies ``P`` parameter vectors of one actor at once: env ``e`` of a batch of ``P x K`` flies vector ``e // K``.

    The actor's network (``actor[0]``, an MLP) runs under :func:`torch.func.vmap` over the
    population with each vector's parameters, then its parameter-free modules (``actor[1]``: the
    ``tanh`` box or the residual head; ``actor[2]``, if any: the proximity shield) map every
    output to the action flown.

    Args:
        actor: an actor of :func:`~torchrl_ctfde.modules.make_actor`.
        flat: ``[P, D]`` parameter vectors, in the order of ``actor[0].parameters()``.

    Examples:
        >>> import torch
        >>> from torchrl_ctfde.envs import UAVPathfindingEnv
        >>> from torchrl_ctfde.modules import make_actor
        >>> from torchrl_ctfde.training.actor_search import PopulationActor
        >>> env = UAVPathfindingEnv(num_envs=4, n_uavs=6, seed=0)
        >>> actor = make_actor(env.observation_dim, num_cells=[], action_center=[0.825, 3.0, 3.0])
        >>> flat = torch.nn.utils.parameters_to_vector(actor[0].parameters()).detach().expand(2, -1)
        >>> td = env.reset()
        >>> a = PopulationActor(actor, flat)(td.clone())["agents", "action"]
        >>> a.shape, bool(torch.allclose(a, actor(td.clone())["agents", "action"]))
        (torch.Size([4, 6, 3]), True)
    """

    def __init__(self, actor, flat: torch.Tensor):
        super().__init__()
        self.actor, self.population = actor, flat.shape[0]
        self.in_keys, self.out_keys = list(actor.in_keys), list(actor.out_keys)
        # the population's parameters as [P, *shape] views of flat, split once
        self.params, offset = {}, 0
        for name, p in actor[0].module.named_parameters():
            self.params[name] = flat[:, offset: offset + p.numel()].reshape(self.population, *p.shape)
            offset += p.numel()
        self._net = vmap(lambda p, x: functional_call(actor[0].module, p, (x,)))

    def forward(self, td):
        net = self.actor[0]
        z = td.get(net.in_keys[0])
        batch = z.shape[:-2]
        z = z.reshape(self.population, -1, *z.shape[-2:])
        pre = self._net(self.params, z)
        td.set(net.out_keys[0], pre.reshape(*batch, *pre.shape[-2:]))
        for module in self.actor.module[1:]:
            td = module(td)
        return td


def recombination_weights(elite: int, kind: str = "equal") -> torch.Tensor:
    """The elite's weights in the refit, best first, summing to one.

    ``"equal"``: the cross-entropy method's ``1 / elite`` each. ``"log"``: CMA-ES's
    ``log(elite + 1/2) - log(i)`` for the ``i``-th best (Hansen, 2016, "The CMA Evolution
    Strategy: A Tutorial"), which leans the mean towards the best candidates.

    Examples:
        >>> from torchrl_ctfde.training.actor_search import recombination_weights
        >>> [round(w, 3) for w in recombination_weights(4, "log").tolist()]
        [0.53, 0.286, 0.143, 0.041]
    """
    if kind == "equal":
        return torch.full((elite,), 1.0 / elite)
    if kind != "log":
        raise ValueError(f"recombination_weights: kind must be 'equal' or 'log', got {kind!r}.")
    w = math.log(elite + 0.5) - torch.log(torch.arange(1, elite + 1, dtype=torch.float32))
    return w / w.sum()


def cem_refit(candidates: torch.Tensor, scores: torch.Tensor, elite: int, sigma_min: float, weights: str = "equal"):
    """The cross-entropy method's refit: weighted mean and std (floored at ``sigma_min``) of the ``elite`` best.

    The variance is the weighted one with the reliability-weights correction,
    ``sum_i w_i (x_i - mu)^2 / (1 - sum_i w_i^2)``: the sample variance for equal weights.

    Args:
        candidates: ``[P, D]`` parameter vectors.
        scores: ``[P]``, higher is better.
        elite: how many of the best are kept (with one, the std is ``sigma_min``).
        sigma_min: the floor of every component's std, which keeps the search searching.
        weights: the elite's weights, :func:`recombination_weights` (``"equal"`` or ``"log"``).

    Returns:
        ``(mu, std, order)``: ``[D]``, ``[D]`` and the candidates' indices, best first.

    Examples:
        >>> import torch
        >>> from torchrl_ctfde.training.actor_search import cem_refit
        >>> mu, std, order = cem_refit(torch.tensor([[0.0], [1.0], [3.0]]), torch.tensor([1.0, 3.0, 2.0]), 2, 0.1)
        >>> mu.tolist(), std.tolist(), order.tolist()
        ([2.0], [1.4142135381698608], [1, 2, 0])
    """
    order = scores.argsort(descending=True)
    best = candidates[order[:elite]]
    if elite == 1:
        return best[0].clone(), torch.full_like(best[0], sigma_min), order
    if weights == "equal":  # the same numbers as the weighted form, summed as the plain method sums them
        return best.mean(0), best.std(0).clamp(min=sigma_min), order
    w = recombination_weights(elite, weights).to(best).unsqueeze(-1)
    mu = (w * best).sum(0)
    std = ((w * (best - mu) ** 2).sum(0) / (1 - (w ** 2).sum())).sqrt()
    return mu, std.clamp(min=sigma_min), order


def sample_population(mu: torch.Tensor, std: torch.Tensor, population: int, mirrored: bool = False) -> torch.Tensor:
    """``population`` candidates ``mu + std eps``, the first ``mu`` itself.

    With ``mirrored`` the others come in pairs ``mu + std eps`` and ``mu - std eps`` (mirrored
    sampling, Brockhoff et al., 2010), so the noise of each pair cancels in the mean of the
    population (one unpaired candidate when ``population - 1`` is odd).

    Examples:
        >>> import torch
        >>> from torchrl_ctfde.training.actor_search import sample_population
        >>> cand = sample_population(torch.zeros(4), torch.ones(4), 5, mirrored=True)
        >>> bool((cand[0] == 0).all()), bool(torch.equal(cand[1:3], -cand[3:5]))
        (True, True)
    """
    if not mirrored:
        cand = mu + std * torch.randn(population, mu.numel())
    else:
        half = torch.randn((population - 1) // 2, mu.numel())
        eps = torch.cat([torch.zeros(1, mu.numel()), half, -half, torch.randn((population - 1) % 2, mu.numel())])
        cand = mu + std * eps
    cand[0] = mu
    return cand


def _set_flat(params, flat: torch.Tensor) -> None:
    """Copies ``flat`` into ``params`` in place (``vector_to_parameters`` would make them views of ``flat``)."""
    with torch.no_grad():
        offset = 0
        for p in params:
            p.copy_(flat[offset: offset + p.numel()].view_as(p))
            offset += p.numel()


def _gradient_steps(cfg: TrainConfig, parts, params, flat: torch.Tensor) -> torch.Tensor:
    """``flat`` moved by ``search.gradient_steps`` Adam steps of the actor loss on replayed batches."""
    _set_flat(params, flat)
    optim = torch.optim.Adam(params, lr=cfg.search.gradient_lr)
    for _ in range(cfg.search.gradient_steps):
        loss, _ = parts.loss.loss_actor(parts.buffer.sample())
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, cfg.optim.max_grad_norm)
        optim.step()
        optim.zero_grad(set_to_none=True)
    parts.critic_optim.zero_grad(set_to_none=True)  # the actor loss reaches no critic parameter; be sure
    return torch.nn.utils.parameters_to_vector(params).detach().clone()


def train_search(cfg: TrainConfig, run_dir: Path, seed: int) -> Dict[str, float]:
    """One CEM-RL run of ``cfg``'s variant in ``run_dir`` (module docstring); resumes from its checkpoint.

    Called by :func:`~torchrl_ctfde.training.train` when ``search.method="cem"``; writes what a
    gradient run writes (``actor.pt``, ``actor_final.pt``, ``checkpoint.pt``, ``scalars/``, plots).

    Returns:
        the final validation metrics of ``actor.pt``, plus ``frames``, ``iterations``
        (generations) and ``wall_time``.
    """
    torch.set_num_threads(cfg.threads)
    run_dir.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(seed)
    random.seed(seed)
    np.random.seed(seed)
    sc = cfg.search
    P, K = sc.population, sc.instances
    cfg = trainer.with_actor_center(cfg, seed, run_dir)
    env = build_env(cfg.env, cfg.algo, num_envs=P * K, seed=seed)
    eval_env = build_env(cfg.env, cfg.algo, num_envs=cfg.logger.eval_instances, seed=cfg.logger.eval_seed)
    parts = build_components(cfg, env)
    params = list(parts.actor[0].module.parameters())
    mu = torch.nn.utils.parameters_to_vector(params).detach().clone()
    std = torch.full_like(mu, sc.sigma_init)
    logger = CSVLogger(exp_name=".", log_dir=str(run_dir))
    log = logger.log_scalar
    generation, frames, wall_before = 0, 0, 0.0
    best = {"score": -float("inf"), "frames": 0, "actor": None}
    saved = {"frames": None, "complete": False}
    ckpt_path = run_dir / trainer.CHECKPOINT
    if ckpt_path.exists():
        state = torch.load(ckpt_path, weights_only=False)
        parts.load_state_dict(state["components"])
        generation, frames, wall_before = state["iteration"], state["frames"], state["wall_time"]
        mu, std, best = state["search"]["mu"], state["search"]["std"], state.get("best", best)
        saved["frames"], saved["complete"] = frames, state.get("complete", False)
        torch.set_rng_state(state["rng"]["torch"])
        trainer._truncate_scalars(run_dir, frames)
    else:
        trainer.start_run_files(cfg, run_dir, eval_env, log)
    _set_flat(params, mu)
    t_start = time.perf_counter()

    def checkpoint(complete: bool = False):
        state = {"complete": complete, "iteration": generation, "frames": frames,
                 "wall_time": wall_before + time.perf_counter() - t_start, "components": parts.state_dict(),
                 "rng": {"torch": torch.get_rng_state()}, "config": OmegaConf.to_container(OmegaConf.structured(cfg)),
                 "best": best, "search": {"mu": mu, "std": std}}
        trainer._write_checkpoint(state, run_dir, keep=cfg.checkpoint.keep, previous_frames=saved["frames"])
        saved["frames"] = frames
        trainer.save_actor_files(cfg, env, run_dir, parts.actor, best, frames)

    def evaluate_and_select():
        trainer.validate_and_select(cfg, eval_env, parts.actor, best, frames, log)

    def keep(td, flying):
        """Stores a random ``store_fraction`` of this step's transitions of the envs still flying."""
        nonlocal flown
        flown += int(flying.sum())
        if not n_grad:  # pure CEM: no critic reads the transitions
            return
        pick = flying & (torch.rand(flying.shape, device=flying.device) < sc.store_fraction)
        if bool(pick.any()):
            parts.buffer.extend(td[pick])

    n_grad = int(round(sc.gradient_fraction * (P - 1)))
    name = "CEM-RL" if n_grad else "CEM"
    bar = None
    if cfg.logger.progress and generation < sc.generations:
        from tqdm.auto import tqdm

        bar = tqdm(total=sc.generations, initial=generation, desc=f"{cfg.algo.name} {name} seed {seed}", unit="gen")
    try:
        while generation < sc.generations and stopping.requested() is None:
            cand = sample_population(mu, std, P, sc.mirrored)
            stats = {}
            if generation >= sc.gradient_after and len(parts.buffer) >= cfg.optim.batch_size and n_grad:
                moved = [_gradient_steps(cfg, parts, params, cand[i]) for i in range(1, 1 + n_grad)]
                stats["search/gradient_move"] = float(torch.stack([m - c for m, c in zip(moved, cand[1:1 + n_grad])])
                                                      .norm(dim=-1).mean())
                cand[1:1 + n_grad] = torch.stack(moved)
            first = sc.seed_base + 100_000 * seed + generation * K
            seeds = [first + k for k in range(K)] * P  # candidate-major: env p K + k flies instance k
            flown = 0
            with torch.no_grad():
                out = episode_summary(env, PopulationActor(parts.actor, cand), tensordict=reset_instances(env, seeds),
                                      on_step=keep)
            frames += flown
            score = (out["return"] - sc.collision_penalty * out["collisions"]).reshape(P, K).mean(1)
            mu, std, order = cem_refit(cand, score, sc.elite, sc.sigma_min, sc.weights)
            if n_grad:
                stats["search/gradient_in_elite"] = float(((order[: sc.elite] >= 1) & (order[: sc.elite] <= n_grad))
                                                          .float().mean())
            _set_flat(params, mu)
            generation += 1
            if n_grad:
                if frames >= cfg.algo.model_warmup_frames:
                    parts.use_model_targets()
                stats.update(trainer._update(cfg, parts, train_actor=False, should_stop=stopping.requested))
            stats.update({"train/episode_return": float(out["return"][:K].mean()),
                          "search/mean_score": float(score[0]), "search/best_score": float(score.max()),
                          "search/median_score": float(score.median()), "search/sigma": float(std.mean()),
                          "time/wall": wall_before + time.perf_counter() - t_start})
            for k, v in stats.items():
                log(k, v, step=frames)
            if bar is not None:
                bar.update(1)
                bar.set_postfix({"mean": f"{score[0]:.3g}", "best": f"{score.max():.3g}"})
            if generation % cfg.logger.eval_every == 0 or generation == sc.generations:
                evaluate_and_select()
            checkpoint()
    finally:
        if bar is not None:
            bar.close()
    if stopping.requested() is not None:
        if saved["frames"] != frames:
            checkpoint()
        raise stopping.TrainingStopped(stopping.requested(), frames, run_dir)
    if not saved["complete"]:
        if best["actor"] is None:
            evaluate_and_select()
        checkpoint(complete=True)
    return trainer.finish_run(cfg, run_dir, eval_env, best, frames, generation,
                              wall_before + time.perf_counter() - t_start, title=f"{cfg.algo.name} ({name}), seed {seed}")
