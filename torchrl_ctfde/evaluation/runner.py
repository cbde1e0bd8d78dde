"""Fly every env of a batch through one stored episode, from seeded or scripted scenes.

The streaming counterpart and the seeded reset are :func:`~torchrl_ctfde.envs.episodes.episode_summary`
(which :func:`rollout_episodes` runs, keeping every step) and :func:`~torchrl_ctfde.envs.episodes.reset_instances`.
"""
from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import EnvBase

from torchrl_ctfde.envs.episodes import episode_summary
from torchrl_ctfde.envs.uav_env import UAVPathfindingEnv

__all__ = ["reset_scene", "rollout_episodes"]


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
        tensordict: start from this tensordict (e.g. from :func:`reset_scene`) instead of a reset.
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
    steps = []  # the stepped tensordicts, "next" filled: step_mdp builds a new one for the next step
    episode_summary(env, policy, tensordict=tensordict, max_steps=max_steps, progress=progress,
                    on_step=lambda td, _: steps.append(td))
    return torch.stack(steps, dim=len(env.batch_size))


def reset_scene(env: EnvBase, start, goal, hazard_position=None, hazard_mask=None, position=None, velocity=None,
                targets=None, seeds=None) -> TensorDictBase:
    """Resets every env of a batch into a scripted scene (``env.reset(td, set_state=True)``, the scene in ``td``).

    The scene rides in the reset's input tensordict, so it goes through ``TransformedEnv`` and its
    transforms (the mean-field observation of the scene, not of a random draw) and through a
    collector's ``reset(tensordict=..., set_state=True)``. Per-env tensors without the batch dim
    (``[n_uavs, 3]``, ``[k, 3]``) are broadcast to every env.

    Args:
        env: a batched :class:`~torchrl_ctfde.envs.UAVPathfindingEnv`, possibly transformed.
        start, goal: ``[num_envs, n_uavs, 3]`` (or ``[n_uavs, 3]``) starts and goals.
        hazard_position: ``[num_envs, k, 3]`` (or ``[k, 3]``) hazard centres, ``k <= k_max`` (default: none).
        hazard_mask: ``[num_envs, k]`` (or ``[k]``) slots in use (default: all given).
        position, velocity: current positions (default ``start``) and velocities (default zero).
        targets: ``[num_envs, n_targets, 3]`` target area centres, for plots (default: kept).
        seeds: optional instance seeds whose hazard redraws the scene then follows (else the env's generator).

    Examples:
        >>> import torch
        >>> from torchrl_ctfde.envs.make import make_uav_env
        >>> from torchrl_ctfde.evaluation import reset_scene
        >>> env = make_uav_env(num_envs=2, n_uavs=2, n_targets=1, seed=0)  # mean-field TransformedEnv
        >>> td = reset_scene(env, start=torch.tensor([[-4.0, 0.0, 2.0], [-4.0, 1.0, 2.0]]),
        ...                  goal=torch.tensor([[4.0, 0.0, 2.0], [4.0, 1.0, 2.0]]),
        ...                  hazard_position=torch.tensor([[0.0, 0.0, 2.0]]))
        >>> width = env.observation_spec["agents", "observation"].shape[-1]
        >>> td["agents", "position"][1, 1].tolist(), td["agents", "observation"].shape[-1] == width
        ([-4.0, 1.0, 2.0], True)
    """
    B = env.batch_size
    entries = dict(start=start, goal=goal, hazard_position=hazard_position, hazard_mask=hazard_mask,
                   position=position, velocity=velocity, targets=targets)
    ndim = {"hazard_mask": 1}
    scene = {}
    for name, value in entries.items():
        if value is None:
            continue
        value = torch.as_tensor(value, device=env.device)
        if value.dim() == ndim.get(name, 2):
            value = value.expand(*B, *value.shape)
        scene[name] = value.clone()  # reset writes into its input: no shared (expanded) memory
    if "hazard_position" in scene:  # pad to the env's hazard slots: the spec's shapes
        hp = scene["hazard_position"]
        K, k = env.observation_spec["hazards", "position"].shape[-2], hp.shape[-2]
        if k > K:
            raise ValueError(f"reset_scene: hazard_position has {k} hazards, the env has {K} slots.")
        mask = scene.pop("hazard_mask", None)
        mask = torch.ones(*B, k, dtype=torch.bool, device=env.device) if mask is None else mask.to(torch.bool).reshape(*B, k)
        scene["hazard_position"] = torch.cat([hp.float(), hp.new_zeros(*B, K - k, 3, dtype=torch.float32)], -2)
        scene["hazard_mask"] = torch.cat([mask, mask.new_zeros(*B, K - k)], -1).unsqueeze(-1)
    keys = UAVPathfindingEnv.SCENE_KEYS
    td = TensorDict({keys[k]: v for k, v in scene.items()}, batch_size=B, device=env.device)
    if seeds is not None:
        td["instance_seed"] = torch.as_tensor(seeds, dtype=torch.int64, device=env.device).reshape(B)
    return env.reset(td, set_state=True)
