"""Run every env of a batch through one episode, stopping when the last one is done."""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import step_mdp

__all__ = ["rollout_episodes"]


def rollout_episodes(
    env: EnvBase,
    policy,
    max_steps: int | None = None,
    tensordict: TensorDictBase | None = None,
    progress: bool = False,
) -> TensorDictBase:
    """Steps all envs until every one has been ``done`` once; returns the ``[num_envs, T]`` rollout.

    Unlike ``env.rollout(..., break_when_any_done=False)`` no env is reset: an env that is
    already done keeps stepping (its UAVs are parked) until the last one finishes, so each
    env's episode is the prefix up to its first ``done`` (see :func:`episode_metrics`).

    Args:
        env: a batched env (``UAVPathfindingEnv``, possibly transformed).
        policy: a callable on tensordicts that writes the action.
        max_steps: step limit (default: ``env.max_steps`` when it has one).
        tensordict: start from this tensordict (e.g. from ``env.set_instance``) instead of a reset.
        progress: show a tqdm bar.

    Examples:
        >>> from torchrl_ctfde.envs import UAVPathfindingEnv
        >>> from torchrl_ctfde.evaluation import rollout_episodes
        >>> from torchrl_ctfde.planners import FixedIFDSPolicy
        >>> env = UAVPathfindingEnv(num_envs=3, seed=0)
        >>> td = rollout_episodes(env, FixedIFDSPolicy())
        >>> bool(td["next", "done"].any(1).all())
        True
    """
    if max_steps is None:
        max_steps = getattr(env, "max_steps", None) or getattr(env.base_env, "max_steps")
    td = env.reset() if tensordict is None else tensordict
    ever_done = torch.zeros(env.batch_size, dtype=torch.bool, device=env.device)
    steps = []
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=max_steps, desc="rollout", leave=False)
    for _ in range(max_steps):
        td = env.step(policy(td))
        steps.append(td)
        ever_done |= td.get(("next", "done")).reshape(ever_done.shape)
        if bar is not None:
            bar.update(1)
        if bool(ever_done.all()):
            break
        td = step_mdp(
            td,
            keep_other=True,
            exclude_action=False,
            reward_keys=env.reward_keys,
            done_keys=env.done_keys,
            action_keys=env.action_keys,
        )
    if bar is not None:
        bar.close()
    return torch.stack(steps, dim=len(env.batch_size))
