"""The IFDS residual search: a residual actor around the tuned constant, searched by the cross-entropy method.

``algo=ifds_residual_search`` (settings: :class:`~torchrl_ctfde.config.SearchConfig`). The actor is
``clamp(a0 + s tanh(h(z)))`` around the run's tuned constant ``a0``
(:class:`~torchrl_ctfde.modules.actor_critic.ResidualHead`; ``h`` linear by default) and reads the
CTFDE observation. Each generation, one iteration on the run harness:

1. ``population`` actors are drawn from a diagonal Gaussian over the actor's parameters (the
   first is its mean ``mu``; with ``search.mirrored`` the others in mirrored pairs);
2. every actor flies ``instances`` fresh seeded training-side instances, all of them in one
   batched env (:class:`PopulationActor`), scored by return per UAV minus
   :data:`~torchrl_ctfde.envs.episodes.COLLISION_PENALTY` per collision;
3. the Gaussian is refitted to the ``elite`` best (equal weights, or CMA-ES's log weights with
   ``search.weights=log``), its std floored at ``sigma_min``.

It trains no critic and no world model. A generation flies ``population x instances`` episodes,
far more env steps than a gradient run's budget: cheap on this env (one batched env), but not
comparable in sample efficiency.
"""
from __future__ import annotations

import math
from typing import Dict, Optional, Sequence, Tuple

import torch
from tensordict.nn import TensorDictModuleBase
from torch.func import functional_call, vmap

from torchrl_ctfde.config import TrainConfig
from torchrl_ctfde.envs.episodes import episode_summary, penalised_return, reset_instances
from torchrl_ctfde.training.algorithm import TrainingAlgorithm
from torchrl_ctfde.training.builders import build_env, policy_spec

__all__ = ["PopulationActor", "ResidualSearchTraining", "cem_refit", "recombination_weights", "sample_population"]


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
        >>> from torchrl_ctfde.training.residual_search import PopulationActor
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
        >>> from torchrl_ctfde.training.residual_search import recombination_weights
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
        >>> from torchrl_ctfde.training.residual_search import cem_refit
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
        >>> from torchrl_ctfde.training.residual_search import sample_population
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


class ResidualSearchTraining(TrainingAlgorithm):
    """The cross-entropy search of ``algo.trainer="residual_search"`` (module docstring).

    Args:
        cfg: the run's config (``search.*``).
        seed: the run's seed: its instances are ``search.seed_base + 100000 seed`` on.
        actor_center: the residual's center (``model.actor_center`` or the run's tuned constant).
        start_action: unused (the residual starts at its center).
    """

    progress_unit = "gen"
    checkpoint_every_iteration = True

    def __init__(self, cfg: TrainConfig, seed: int, actor_center: Optional[Sequence[float]] = None,
                 start_action: Optional[Sequence[float]] = None):
        self.cfg, self.seed = cfg, seed
        sc = cfg.search
        self.env = build_env(cfg.env, cfg.algo, num_envs=sc.population * sc.instances, seed=seed)
        self.envs = [self.env]
        self.actor = policy_spec(cfg.env, cfg.algo, cfg.model, actor_center).make_actor()
        self._params = list(self.actor[0].module.parameters())
        self.mu = torch.nn.utils.parameters_to_vector(self._params).detach().clone()
        self.std = torch.full_like(self.mu, sc.sigma_init)
        self.generation = 0

    def iterations_left(self, frames: int, iteration: int) -> bool:
        return self.generation < self.cfg.search.generations

    @torch.no_grad()
    def iteration(self, frames: int) -> Tuple[int, Dict[str, float]]:
        sc = self.cfg.search
        P, K = sc.population, sc.instances
        cand = sample_population(self.mu, self.std, P, sc.mirrored)
        first = sc.seed_base + 100_000 * self.seed + self.generation * K
        seeds = [first + k for k in range(K)] * P  # candidate-major: env p K + k flies instance k
        flown = 0

        def count(td, flying):
            nonlocal flown
            flown += int(flying.sum())

        out = episode_summary(self.env, PopulationActor(self.actor, cand), tensordict=reset_instances(self.env, seeds),
                              on_step=count)
        score = penalised_return(out["return"], out["collisions"]).reshape(P, K).mean(1)
        self.mu, self.std, _ = cem_refit(cand, score, sc.elite, sc.sigma_min, sc.weights)
        _set_flat(self._params, self.mu)
        self.generation += 1
        return flown, {"train/episode_return": float(out["return"][:K].mean()),
                       "search/mean_score": float(score[0]), "search/best_score": float(score.max()),
                       "search/median_score": float(score.median()), "search/sigma": float(self.std.mean())}

    def progress(self, frames: int, iteration: int) -> Tuple[int, int]:
        return self.generation, self.cfg.search.generations

    def postfix(self, stats: Dict[str, float]) -> Dict[str, str]:
        return {"mean": f"{stats['search/mean_score']:.3g}", "best": f"{stats['search/best_score']:.3g}"}

    def state_dict(self) -> dict:
        return {"mu": self.mu, "std": self.std, "generation": self.generation}

    def load_state_dict(self, state: dict) -> None:
        self.mu, self.std, self.generation = state["mu"], state["std"], int(state["generation"])
        _set_flat(self._params, self.mu)
