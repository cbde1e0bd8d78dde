"""Fly every env of a batch through one episode (stored, or summarised on the fly), from seeded instances."""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import step_mdp

__all__ = ["episode_summary", "reset_instances", "reset_scene", "rollout_episodes"]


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
        >>> from torchrl_ctfde.evaluation import reset_instances
        >>> env = UAVPathfindingEnv(num_envs=3, seed=0)
        >>> td = reset_instances(env, [7, 8, 7])
        >>> alone = UAVPathfindingEnv(num_envs=1, seed=8).reset()
        >>> bool((td["agents", "start"][1] == alone["agents", "start"][0]).all())
        True
    """
    from tensordict import TensorDict

    seeds = torch.as_tensor(seeds, dtype=torch.int64, device=env.device).reshape(env.batch_size)
    return env.reset(TensorDict({"instance_seed": seeds}, batch_size=env.batch_size, device=env.device),
                     set_state=True)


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
    from tensordict import TensorDict

    from torchrl_ctfde.envs import UAVPathfindingEnv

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


def episode_summary(
    env: EnvBase,
    policy,
    tensordict: TensorDictBase | None = None,
    max_steps: int | None = None,
    progress: bool = False,
    on_step=None,
) -> dict:
    """Flies every env of a batch through one episode and returns its metrics, without storing it.

    The streaming counterpart of :func:`rollout_episodes` followed by
    :func:`~torchrl_ctfde.evaluation.episode_metrics`: the same metrics, as ``[num_envs]``
    tensors, in memory that does not grow with the episode (for thousands of envs).

    Args:
        env, policy, tensordict, max_steps, progress: as in :func:`rollout_episodes`.
        on_step: ``None`` or a callable ``on_step(td, flying)`` called after every step with the
            stepped tensordict (``"next"`` filled) and the ``[num_envs]`` bool mask of the envs
            whose episode had not ended before that step (e.g. to keep some transitions).

    Returns:
        ``{"success", "steps", "return", "return_total", "collisions", "path_length",
        "reached_fraction"}``, each ``[num_envs]`` float.

    Examples:
        >>> from torchrl_ctfde.envs import UAVPathfindingEnv
        >>> from torchrl_ctfde.evaluation import episode_metrics, episode_summary, rollout_episodes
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
