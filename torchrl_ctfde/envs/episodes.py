"""Episodes on seeded instances, and the score that selects among them.

:func:`reset_instances` puts every env of a batch on a seeded instance, :func:`episode_summary`
flies the batch through one episode and keeps only its metrics, and :func:`penalised_return` is
the one selection score (tuning a constant, choosing the saved actor). They sit on the envs floor
so that planners and training use them without the evaluation package, which re-exports them.
"""
from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import step_mdp

__all__ = ["COLLISION_PENALTY", "episode_summary", "penalised_return", "reset_instances"]

#: Return per UAV that one collision per instance costs in a score (tuning, and the trainer's
#: validation selection of the saved actor).
COLLISION_PENALTY = 2.0


def penalised_return(returns, collisions, penalty: float = COLLISION_PENALTY):
    """The selection score: return per UAV minus ``penalty`` per collision (Co.), numbers or tensors.

    Examples:
        >>> import torch
        >>> penalised_return(torch.tensor([-10.0, -12.0]), torch.tensor([1.0, 0.0])).tolist()
        [-12.0, -12.0]
        >>> penalised_return(-10.0, 3, penalty=0.5)
        -11.5
    """
    return returns - penalty * collisions


def reset_instances(env: EnvBase, seeds) -> TensorDictBase:
    """Resets every env of a batch to a seeded instance (``env.reset(..., set_state=True)``).

    Env ``b`` then flies instance ``seeds[b]`` exactly as ``UAVPathfindingEnv(num_envs=1,
    seed=seeds[b])`` does (same starts, goals, first hazards and hazard redraws), whatever the
    batch size and whatever the other envs fly, so many methods, actions or seeds can be flown
    on the same instances in one batch. Works through ``TransformedEnv``.

    Args:
        env: a batched :class:`~torchrl_ctfde.envs.UAVPathfindingEnv`, possibly transformed.
        seeds: ``num_envs`` non-negative integer seeds (repeats allowed).

    Examples:
        >>> from torchrl_ctfde.envs import UAVPathfindingEnv
        >>> from torchrl_ctfde.envs.episodes import reset_instances
        >>> env = UAVPathfindingEnv(num_envs=3, seed=0)
        >>> td = reset_instances(env, [7, 8, 7])
        >>> alone = UAVPathfindingEnv(num_envs=1, seed=8).reset()
        >>> bool((td["agents", "start"][1] == alone["agents", "start"][0]).all())
        True
    """
    seeds = torch.as_tensor(seeds, dtype=torch.int64, device=env.device).reshape(env.batch_size)
    return env.reset(TensorDict({"instance_seed": seeds}, batch_size=env.batch_size, device=env.device),
                     set_state=True)


def episode_summary(
    env: EnvBase,
    policy,
    tensordict: TensorDictBase | None = None,
    max_steps: int | None = None,
    progress: bool = False,
    on_step=None,
) -> dict:
    """Flies every env of a batch through one episode and returns its metrics, without storing it.

    The streaming counterpart of :func:`~torchrl_ctfde.evaluation.rollout_episodes` followed by
    :func:`~torchrl_ctfde.evaluation.episode_metrics`: the same metrics, as ``[num_envs]``
    tensors, in memory that does not grow with the episode (for thousands of envs).

    Args:
        env, policy, tensordict, max_steps, progress: as in :func:`~torchrl_ctfde.evaluation.rollout_episodes`.
        on_step: ``None`` or a callable ``on_step(td, flying)`` called after every step with the
            stepped tensordict (``"next"`` filled) and the ``[num_envs]`` bool mask of the envs
            whose episode had not ended before that step (e.g. to keep some transitions).

    Returns:
        ``{"success", "steps", "return", "return_total", "collisions", "path_length",
        "reached_fraction"}``, each ``[num_envs]`` float.

    Examples:
        >>> from torchrl_ctfde.envs import UAVPathfindingEnv
        >>> from torchrl_ctfde.envs.episodes import episode_summary
        >>> from torchrl_ctfde.evaluation import episode_metrics, rollout_episodes
        >>> from torchrl_ctfde.planners import FixedIFDSPolicy
        >>> env = UAVPathfindingEnv(num_envs=2, seed=0)
        >>> s = episode_summary(env, FixedIFDSPolicy())
        >>> _ = env.set_seed(0)
        >>> rows = episode_metrics(rollout_episodes(env, FixedIFDSPolicy()))
        >>> abs(s["return"][1].item() - rows[1]["return"]) < 1e-4
        True
    """
    if max_steps is None:
        max_steps = getattr(env, "max_steps", None) or getattr(env.base_env, "max_steps")
    td = env.reset() if tensordict is None else tensordict
    shape = env.batch_size
    dev = env.device
    ever_done = torch.zeros(shape, dtype=torch.bool, device=dev)
    out = {k: torch.zeros(shape, device=dev) for k in
           ("success", "steps", "return", "return_total", "collisions", "path_length", "reached_fraction")}
    per_agent = None
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=max_steps, desc="episodes", leave=False)
    for t in range(max_steps):
        td = env.step(policy(td))
        if on_step is not None:
            on_step(td, ~ever_done)
        nxt = td.get("next")
        reward = nxt.get(("agents", "reward"))[..., 0]
        if per_agent is None:
            per_agent = torch.zeros_like(reward)
        per_agent = per_agent + reward * (~ever_done).unsqueeze(-1)
        done = nxt.get("done").reshape(shape)
        last = t == max_steps - 1
        ending = (done | last) & ~ever_done
        if bool(ending.any()):
            info = nxt.get(("agents", "info"))
            now = {
                "success": nxt.get("terminated").reshape(shape).float(),
                "steps": torch.full(shape, float(t + 1), device=dev),
                "return": per_agent.mean(-1),
                "return_total": per_agent.sum(-1),
                "collisions": info.get("collisions")[..., 0].sum(-1).float(),
                "path_length": info.get("path_length")[..., 0].mean(-1),
                "reached_fraction": info.get("reached")[..., 0].float().mean(-1),
            }
            for k, v in now.items():
                out[k] = torch.where(ending, v, out[k])
        ever_done = ever_done | done
        if bar is not None:
            bar.update(1)
        if bool(ever_done.all()):
            break
        td = step_mdp(td, keep_other=True, exclude_action=False, reward_keys=env.reward_keys,
                      done_keys=env.done_keys, action_keys=env.action_keys)
    if bar is not None:
        bar.close()
    return out
