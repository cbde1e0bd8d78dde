"""Model-based multi-step value targets of the MPC-based MARL method (paper section IV-C).

* :class:`AdaptiveHorizon`: the per-sample prediction step ``N`` of eq. (23).
* :class:`MultiStepModelValueEstimator`: a TorchRL value estimator building the targets of
  eq. (20) from imagined rollouts of a world model; plugs into a stock
  :class:`~torchrl.objectives.DDPGLoss` (first term of eq. (19)).
* :class:`MultiStepDDPGLoss`: the smallest :class:`~torchrl.objectives.DDPGLoss` subclass whose
  critic loss is the full sum of eq. (19) over the imagined steps.
"""
from __future__ import annotations

import math
from contextlib import nullcontext
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from tensordict.utils import NestedKey, unravel_key
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import DDPGLoss
from torchrl.objectives.utils import distance_loss
from torchrl.objectives.value import ValueEstimatorBase

from torchrl_ctfde.modules.world_model import world_model_keys
from torchrl_ctfde.objectives.world_model_loss import (
    get_transition,
    model_prediction,
    per_sample_model_error,
    transition_keys,
)
from torchrl_ctfde.validation import check_int, check_number

__all__ = ["AdaptiveHorizon", "MultiStepDDPGLoss", "MultiStepModelValueEstimator"]


class AdaptiveHorizon:
    """Adaptive prediction step ``N`` of eq. (23).

    ``N(z_c, a_c) = clamp(floor(n_base - eps2 * F(z_c, a_c)), 1, n_max)`` where
    ``F = eps1 L_lambda + (1 - eps1) L_mu`` is the per-sample model error of eq. (22).
    A non-finite error (a diverged model) gives ``N = 1``.

    Keyword Args:
        n_base (float): ``N_base``, at least 1. Defaults to ``6`` (the paper).
        n_max (int): ``N_max``, at least 1. Defaults to ``5`` (the paper).
        eps1 (float): weight of ``L_lambda`` in ``F``, in ``[0, 1]``. Defaults to ``0.25``.
        eps2 (float): slope of ``N`` in ``F``, non-negative. Defaults to ``0.66``.

    Examples:
        >>> import torch
        >>> horizon = AdaptiveHorizon(n_base=6, n_max=5, eps1=0.25, eps2=0.66)
        >>> horizon(torch.tensor([0.0, 2.0, 4.0, 100.0]))
        tensor([5, 4, 3, 1])
    """

    def __init__(
        self, *, n_base: float = 6, n_max: int = 5, eps1: float = 0.25, eps2: float = 0.66
    ) -> None:
        check_number("n_base", n_base, 1)
        self.n_base = n_base
        self.n_max = check_int("n_max", n_max)
        self.eps1 = check_number("eps1", eps1, 0, 1)
        self.eps2 = check_number("eps2", eps2, 0)

    @property
    def max_horizon(self) -> int:
        """The largest horizon this rule can return, ``min(n_max, floor(n_base))``."""
        return min(self.n_max, int(math.floor(self.n_base)))

    def model_error(self, observation_error: torch.Tensor, reward_error: torch.Tensor) -> torch.Tensor:
        """``F = eps1 * L_lambda + (1 - eps1) * L_mu`` (eq. (22))."""
        return self.eps1 * observation_error + (1.0 - self.eps1) * reward_error

    def __call__(self, model_error: torch.Tensor) -> torch.Tensor:
        """Returns the integer horizon (``torch.long``) for each entry of ``model_error``."""
        model_error = torch.as_tensor(model_error)
        error = torch.where(
            torch.isfinite(model_error), model_error, torch.full_like(model_error, math.inf)
        )
        n = torch.floor(self.n_base - self.eps2 * error)
        return n.clamp(1, self.n_max).to(torch.long)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(n_base={self.n_base}, n_max={self.n_max}, "
            f"eps1={self.eps1}, eps2={self.eps2})"
        )


def _lift(t: torch.Tensor, ndim: int) -> torch.Tensor:
    """Appends singleton dims so that ``t`` broadcasts against a tensor with ``ndim`` dims."""
    return t.reshape(t.shape + (1,) * (ndim - t.ndim))


def _all_finite(x: torch.Tensor, batch_dims: int) -> torch.Tensor:
    """``[*B]``: every entry of a sample is finite."""
    return torch.isfinite(x.reshape(*x.shape[:batch_dims], -1)).all(-1)


def _zero_beyond(x: torch.Tensor, keep: torch.Tensor) -> torch.Tensor:
    """``x [*B, K, ...]`` with the steps ``keep [*B, K]`` is False for set to zero."""
    return torch.where(_lift(keep, x.ndim), x, torch.zeros((), dtype=x.dtype, device=x.device))


def _take_step(x: torch.Tensor, index: torch.Tensor, dim: int) -> torch.Tensor:
    """``x[b..., index[b...], ...]``: picks one step per sample along ``dim``."""
    index = _lift(index, x.ndim).expand(*index.shape, 1, *x.shape[dim + 1 :])
    return x.gather(dim, index).squeeze(dim)


class MultiStepModelValueEstimator(ValueEstimatorBase):
    r"""Model-based ``N``-step value target (eqs. (20), (22), (23)).

    From replay samples ``(z_c, a_c, r_c, z_{c+1})`` the estimator rolls the world model forward
    with the (target) policy, under :func:`torch.no_grad`, and returns for every sample

    .. math::
        y_{c+n} = \sum_{m=n}^{N-1} \gamma^{m-n} \hat r_{c+m}
                  + \gamma^{N-n} Q'(\hat z_{c+N}, \pi'(\hat z_{c+N})),

    :meth:`value_estimate` returning ``y_c`` (``n = 0``), :meth:`imagine` all of
    ``y_c, ..., y_{c+N-1}`` with the imagined states and actions they belong to.

    Choices where the paper is silent:

    * **First step is real.** ``r_c`` and ``z_{c+1}`` come from the sample (``\hat r_c = r_c``,
      ``\hat z_{c+1} = z_{c+1}``); the model only imagines steps ``c+1, ...``. Hence ``N = 1`` is
      exactly TD(0) on the real transition whatever the model.
    * **Terminal states.** The real ``("next", terminated)`` of the sample stops bootstrapping
      and imagination: a terminated sample's target is ``r_c`` (per agent for per-agent flags;
      the joint rollout goes on for the other agents, and :meth:`imagine`'s ``mask`` drops the
      terminated agents' imagined steps). A truncation (``done`` without
      ``terminated``) is not an MDP termination, so it bootstraps as in TD(0). Imagined steps are
      non-terminal (the world model has no done head). If the sample holds
      ``steps_to_next_obs`` (TorchRL's ``MultiStep`` transform), the first discount is
      ``gamma ** steps_to_next_obs``, as in :class:`~torchrl.objectives.value.TD0Estimator`.
    * **Policy in imagination.** Imagined actions and the bootstrap use the actor and critic of
      ``value_network`` with the parameters the loss passes (``target_params``: DDPG's target
      actor, which is the detached current actor when ``delay_actor=False``, and target critic).
    * **Model error.** For an adaptive horizon, ``F`` is the world model's per-sample error on the
      real step ``(z_c, a_c) -> (z_{c+1}, r_c)`` (:func:`~torchrl_ctfde.objectives.per_sample_model_error`).
    * **A diverging model.** An imagined step whose state, action or reward is not finite ends
      that sample's rollout: its horizon is cut to the last finite step (never below 1, the real
      step), and the masked entries of the imagined steps are zeros, so targets and critic
      gradients stay finite whatever the model predicts; a terminated sample's target is exactly
      ``r_c`` (no ``0 * inf``).
    * **Vectorised.** The whole batch is rolled ``max(N)`` steps (at most ``N_max``) and the
      per-sample horizon is applied by masking; the only Python loop is over the imagined steps.
      The critic is called once, on each sample's ``z_{c+N}``.

    The per-sample ``horizon`` (``torch.long``; its mean is the paper's Fig. 6) and ``model_error``
    are written into the input tensordict, as :class:`~torchrl.objectives.DDPGLoss` writes
    ``td_error``. The world model is held by reference, not registered as a sub-module: it is
    trained by :class:`~torchrl_ctfde.objectives.ObservationRewardModelLoss` and is not in the
    parameters or the ``state_dict`` of a loss that owns this estimator.

    Keyword Args:
        gamma (float): discount factor in ``[0, 1]``.
        value_network (TensorDictSequential): the loss's actor-critic, i.e. a two-module
            sequence ``(actor, critic)`` such as :attr:`DDPGLoss.actor_critic
            <torchrl.objectives.DDPGLoss>`: the actor reads the observation and writes the action,
            the critic reads both and writes the value key.
        world_model (TensorDictModuleBase): a :class:`~torchrl_ctfde.modules.ObservationRewardModel` or any
            module with ``in_keys == [observation, action]`` and
            ``out_keys == [next_observation, reward]``.
        horizon (int or AdaptiveHorizon): a fixed ``N >= 1``, or the adaptive rule of
            eq. (23). Defaults to ``AdaptiveHorizon()`` (the paper's constants).
        device (torch.device, optional): device of the ``gamma`` buffer.

    The default keys are TorchRL's multi-agent ones of the group ``"agents"`` (as in TorchRL's
    MADDPG example), so the loss's ``set_keys`` may come before or after ``make_value_estimator``
    (after it, it forwards ``value``, ``reward``, ``done`` and ``terminated`` here).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.modules import MultiAgentMLP
        >>> from torchrl.objectives import DDPGLoss
        >>> from torchrl_ctfde.modules import ObservationRewardModel
        >>> n, d, k = 3, 4, 2
        >>> actor = TensorDictModule(
        ...     MultiAgentMLP(d, k, n, centralized=False, share_params=True, depth=1, num_cells=8),
        ...     in_keys=[("agents", "observation")], out_keys=[("agents", "action")])
        >>> critic = TensorDictModule(
        ...     MultiAgentMLP(d + k, 1, n, centralized=True, share_params=True, depth=1, num_cells=8),
        ...     in_keys=[("agents", "observation"), ("agents", "action")],
        ...     out_keys=[("agents", "state_action_value")])
        >>> loss = DDPGLoss(actor, critic, delay_value=True)
        >>> loss.set_keys(state_action_value=("agents", "state_action_value"),
        ...     reward=("agents", "reward"), done=("agents", "done"),
        ...     terminated=("agents", "terminated"))
        >>> world_model = ObservationRewardModel(n, d, k, num_cells=(16,))
        >>> estimator = MultiStepModelValueEstimator(
        ...     gamma=0.99, value_network=loss.actor_critic, world_model=world_model,
        ...     horizon=AdaptiveHorizon(n_base=6, n_max=5, eps1=0.25, eps2=0.66))
        >>> _ = loss.make_value_estimator(estimator)
        >>> B = 8
        >>> data = TensorDict({
        ...     "agents": {"observation": torch.randn(B, n, d), "action": torch.randn(B, n, k)},
        ...     "next": {"agents": {"observation": torch.randn(B, n, d),
        ...         "reward": torch.randn(B, n, 1), "done": torch.zeros(B, n, 1, dtype=torch.bool),
        ...         "terminated": torch.zeros(B, n, 1, dtype=torch.bool)}},
        ... }, batch_size=[B])
        >>> out = loss(data)
        >>> data["horizon"].shape
        torch.Size([8])
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys (every key is redeclared so :meth:`set_keys` accepts it).

        Attributes:
            advantage (NestedKey): advantage written by :meth:`forward`. Defaults to ``"advantage"``.
            value_target (NestedKey): target written by :meth:`forward` (and the target entry of
                :meth:`imagine`). Defaults to ``"value_target"``.
            value (NestedKey): the critic's output. Defaults to ``("agents", "state_action_value")``.
            reward (NestedKey): reward, read under ``"next"``. Defaults to ``("agents", "reward")``.
            done (NestedKey): done flag, read under ``"next"``. Defaults to ``("agents", "done")``.
            terminated (NestedKey): termination flag, read under ``"next"``.
                Defaults to ``("agents", "terminated")``.
            steps_to_next_obs (NestedKey): optional number of env steps of the real transition.
                Defaults to ``"steps_to_next_obs"``.
            sample_log_prob (NestedKey): unused, kept for the ``ValueEstimatorBase`` contract.
            observation (NestedKey): the observation (the actor's input, the world model's
                ``z``); the real next one is read under ``"next"``.
                Defaults to ``("agents", "observation")``.
            action (NestedKey): the action (the actor's output). Defaults to ``("agents", "action")``.
            horizon (NestedKey): where the per-sample horizon ``N`` is written.
                Defaults to ``"horizon"``.
            model_error (NestedKey): where the per-sample model error ``F`` is written (adaptive
                horizon only). Defaults to ``"model_error"``.
            mask (NestedKey): in :meth:`imagine`'s trajectory, whether step ``n`` counts
                (``n < N`` and not past a real termination). Defaults to ``"mask"``.
        """

        advantage: NestedKey = "advantage"
        value_target: NestedKey = "value_target"
        value: NestedKey = ("agents", "state_action_value")
        reward: NestedKey = ("agents", "reward")
        done: NestedKey = ("agents", "done")
        terminated: NestedKey = ("agents", "terminated")
        steps_to_next_obs: NestedKey = "steps_to_next_obs"
        sample_log_prob: NestedKey = "sample_log_prob"
        observation: NestedKey = ("agents", "observation")
        action: NestedKey = ("agents", "action")
        horizon: NestedKey = "horizon"
        model_error: NestedKey = "model_error"
        mask: NestedKey = "mask"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    last_rollout: TensorDictBase | None = None

    def __init__(
        self,
        *,
        gamma: float | torch.Tensor,
        value_network: TensorDictSequential,
        world_model: TensorDictModuleBase,
        horizon: int | AdaptiveHorizon | None = None,
        device: torch.device | None = None,
    ) -> None:
        if not isinstance(value_network, TensorDictSequential) or len(value_network.module) != 2:
            raise TypeError(
                "value_network must be an actor-critic TensorDictSequential(actor, critic), such "
                "as DDPGLoss.actor_critic or torchrl.modules.ActorCriticWrapper(actor, critic), "
                f"got {type(value_network).__name__}."
            )
        if not isinstance(world_model, TensorDictModuleBase):
            raise TypeError(
                f"world_model must be a TensorDict module, got {type(world_model).__name__}."
            )
        world_model_keys(world_model)
        gamma_value = check_number("gamma", float(gamma), 0, 1)
        if horizon is None:
            horizon = AdaptiveHorizon()
        if isinstance(horizon, bool) or not isinstance(horizon, (int, AdaptiveHorizon)):
            raise TypeError(
                f"horizon must be an int or an AdaptiveHorizon, got {type(horizon).__name__}."
            )
        if isinstance(horizon, int):
            check_int("horizon", horizon)
        super().__init__(value_network=value_network, differentiable=False, device=device)
        self.__dict__["world_model"] = world_model
        self.horizon = horizon
        self.register_buffer("gamma", torch.tensor(gamma_value, device=self._device))

    @property
    def actor(self) -> TensorDictModuleBase:
        return self.value_network.module[0]

    @property
    def critic(self) -> TensorDictModuleBase:
        return self.value_network.module[1]

    @property
    def in_keys(self) -> list[NestedKey]:
        keys = self.tensor_keys
        return [*transition_keys(keys), *(unravel_key(("next", k)) for k in (keys.done, keys.terminated))]

    @property
    def out_keys(self) -> list[NestedKey]:
        keys = self.tensor_keys
        return [keys.advantage, keys.value_target, keys.horizon, keys.model_error]

    def _check_value_network(self) -> None:
        keys = self.tensor_keys
        obs, action, value = (unravel_key(k) for k in (keys.observation, keys.action, keys.value))
        actor_in, actor_out, critic_in, critic_out = (
            {unravel_key(k) for k in keys_} for keys_ in
            (self.actor.in_keys, self.actor.out_keys, self.critic.in_keys, self.critic.out_keys)
        )
        for ok, rule in (
            (actor_in == {obs}, f"actor must read exactly the observation key {obs!r} (the only input the world "
                                f"model predicts), got in_keys {sorted(actor_in, key=str)}"),
            (action in actor_out, f"actor must write the action key {action!r}, got out_keys {self.actor.out_keys}"),
            (critic_in <= {obs, action}, f"critic may read only {obs!r} and {action!r}, got in_keys "
                                         f"{sorted(critic_in, key=str)}"),
            (value in critic_out, f"critic must write the value key {value!r}, got out_keys {self.critic.out_keys}"),
        ):
            if not ok:
                raise KeyError(f"value_network's {rule}.")

    def _loaded(self, params: TensorDictBase | None):
        """``params`` in ``value_network`` within a ``with`` block (its own ones if ``None``)."""
        if params is None:
            return nullcontext()
        return params.to_module(self.value_network, preserve_module_state=False)

    def _act(self, observation: torch.Tensor, batch_size: torch.Size) -> torch.Tensor:
        keys = self.tensor_keys
        td = TensorDict({keys.observation: observation}, batch_size=batch_size)
        return self.actor(td).get(keys.action)

    def _get_terminated(self, tensordict: TensorDictBase, like: torch.Tensor) -> torch.Tensor:
        keys = self.tensor_keys
        done = tensordict.get(("next", keys.done), None)
        terminated = tensordict.get(("next", keys.terminated), done)
        if terminated is None:
            raise KeyError(
                f"the tensordict has neither {('next', keys.terminated)!r} nor "
                f"{('next', keys.done)!r}."
            )
        batch_dims = tensordict.batch_dims
        if terminated.shape != like.shape:
            # e.g. a root [*B, 1] flag for per-agent [*B, n, 1] rewards
            head, tail = terminated.shape[:batch_dims], terminated.shape[batch_dims:]
            terminated = terminated.reshape(*head, *(1,) * (like.ndim - terminated.ndim), *tail)
            terminated = terminated.expand_as(like)
        return terminated.bool()

    def imagine(
        self, tensordict: TensorDictBase, target_params: TensorDictBase | None = None
    ) -> TensorDictBase:
        """Rolls the world model out and returns the targets of every imagined step.

        Args:
            tensordict (TensorDictBase): replay samples, batch size ``[*B]``.
            target_params (TensorDictBase, optional): parameters for ``value_network``
                (what :class:`~torchrl.objectives.DDPGLoss` passes). If ``None``, the module's own
                parameters are used.

        Returns:
            a tensordict of batch size ``[*B]`` with the ``horizon`` entry ``N``, the
            ``model_error`` entry ``F`` (adaptive horizon only) and, under ``"imagined"``, a
            tensordict of batch size ``[*B, K]`` (``K = max(N)``) with, for step ``n``, the
            observation ``z_{c+n}`` and action ``a_{c+n}`` (``n = 0``: the real ones), the target
            ``y_{c+n}`` under ``value_target`` and the boolean ``mask`` (shaped like the
            target): ``n < N``, and for ``n >= 1`` the real step not terminated. All tensors are
            detached.
        """
        keys = self.tensor_keys
        self._check_value_network()
        batch_size = tensordict.batch_size
        if len(batch_size) < 1:
            raise RuntimeError(
                f"expected a tensordict with at least one batch dimension, got {batch_size}."
            )
        bdims = len(batch_size)
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            observation, action, next_observation, reward = get_transition(tensordict, keys)
            if next_observation.shape != observation.shape:
                raise ValueError(
                    f"{('next', keys.observation)!r} has shape {tuple(next_observation.shape)}, "
                    f"expected the observation's {tuple(observation.shape)}."
                )
            not_terminated = (~self._get_terminated(tensordict, reward)).to(reward.dtype)
            gamma = self.gamma.to(reward.device, reward.dtype)
            steps = tensordict.get(keys.steps_to_next_obs, None)
            gamma_first = gamma if steps is None else gamma ** _lift(
                steps.reshape(batch_size).to(reward.dtype), reward.ndim
            )

            if isinstance(self.horizon, AdaptiveHorizon):
                model_error, _, _ = per_sample_model_error(
                    self.world_model, observation, action, next_observation, reward, batch_size,
                    eps1=self.horizon.eps1,
                )
                horizon = self.horizon(model_error)
            else:
                model_error = None
                horizon = torch.full(batch_size, self.horizon, dtype=torch.long, device=reward.device)
            n_steps = int(horizon.max()) if horizon.numel() else 1

            with self._loaded(target_params):
                # states[j] = z_{c+j+1}, actions[j] = pi'(z_{c+j+1}), rewards[j] = r_{c+j}
                states, actions, rewards = [next_observation], [], [reward]
                for j in range(n_steps):
                    actions.append(self._act(states[j], batch_size))
                    if j + 1 < n_steps:
                        z, r = model_prediction(
                            self.world_model, states[j], actions[j], batch_size, reward_shape=reward.shape
                        )
                        states.append(z)
                        rewards.append(r)
                # a sample's rollout ends before its first non-finite imagined step
                finite = [_all_finite(states[j], bdims) & _all_finite(actions[j], bdims)
                          & _all_finite(rewards[j], bdims) for j in range(n_steps)]
                finite[0] = torch.ones_like(finite[0])  # z_{c+1} and r_c are real
                usable = torch.stack(finite, -1).long().cumprod(-1).sum(-1).clamp(min=1)
                horizon = torch.minimum(horizon, usable)
                traj_size = torch.Size([*batch_size, n_steps])
                all_states = torch.stack(states, bdims)
                all_actions = torch.stack(actions, bdims)
                # only Q'(z_{c+N}, pi'(z_{c+N})) is needed: one critic call on [*B], not [*B, K]
                last = horizon - 1
                critic_td = TensorDict(
                    {
                        keys.observation: _take_step(all_states, last, bdims),
                        keys.action: _take_step(all_actions, last, bdims),
                    },
                    batch_size=batch_size,
                )
                bootstrap = self.critic(critic_td).get(keys.value)

            ndim = reward.ndim
            horizon_b = _lift(horizon, ndim)
            # backward recursion y_n = r_n + gamma * V_{n+1}, with V_{N} the bootstrap value and
            # V_{n+1} = y_{n+1} below the horizon; entries at n >= N are masked out
            value_next = bootstrap
            targets = [None] * n_steps
            for n in range(n_steps - 1, 0, -1):
                targets[n] = rewards[n] + gamma * value_next
                value_next = torch.where(horizon_b == n, bootstrap, targets[n])
            # where, not a product: a terminated sample's target is r_c even if V is not finite
            targets[0] = torch.where(not_terminated.bool(), rewards[0] + gamma_first * value_next, rewards[0])

            steps_range = _lift(torch.arange(n_steps, device=horizon.device), ndim - bdims + 1)
            # step n of sample b counts if n < N_b; imagined steps n >= 1 only for the agents
            # whose real step did not terminate
            mask = (steps_range < horizon_b.unsqueeze(bdims)) & (
                (steps_range == 0) | not_terminated.bool().unsqueeze(bdims)
            )
            step_in = torch.arange(n_steps, device=horizon.device) < horizon.unsqueeze(-1)  # [*B, K]
            imagined = TensorDict(
                {
                    keys.observation: _zero_beyond(
                        torch.stack([observation, *states[: n_steps - 1]], bdims), step_in
                    ),
                    keys.action: _zero_beyond(
                        torch.stack([action.to(all_actions.dtype), *actions[: n_steps - 1]], bdims),
                        step_in,
                    ),
                    keys.value_target: torch.stack(targets, bdims).nan_to_num(0.0, 0.0, 0.0),  # finite where masked
                    keys.mask: mask,
                },
                batch_size=traj_size,
            )
            out = TensorDict({keys.horizon: horizon, "imagined": imagined}, batch_size=batch_size)
            if model_error is not None:
                out.set(keys.model_error, model_error)
        return out

    def value_estimate(
        self,
        tensordict: TensorDictBase,
        target_params: TensorDictBase | None = None,
        next_value: torch.Tensor | None = None,
        **kwargs,
    ) -> torch.Tensor:
        """Returns the target ``y_c`` of every sample, shaped like the reward (e.g. ``[*B, n_agents, 1]``).

        Also writes the per-sample ``horizon`` (and ``model_error``) into ``tensordict`` and keeps
        the output of :meth:`imagine` until the next call (under ``last_rollout``), from which
        :class:`MultiStepDDPGLoss` reads the imagined steps.

        Args:
            tensordict (TensorDictBase): replay samples.
            target_params (TensorDictBase, optional): parameters for ``value_network``.
            next_value (torch.Tensor, optional): not supported: the bootstrap values come from the
                imagined states.
        """
        if next_value is not None:
            raise ValueError(
                "next_value is not supported by MultiStepModelValueEstimator: it bootstraps from "
                "imagined states, not from the real next state."
            )
        keys = self.tensor_keys
        self.last_rollout = out = self.imagine(tensordict, target_params=target_params)
        tensordict.update(out.select(keys.horizon, keys.model_error, strict=False))
        return out.get(("imagined", keys.value_target)).select(tensordict.batch_dims, 0)

    def forward(
        self,
        tensordict: TensorDictBase,
        *,
        params: TensorDictBase | None = None,
        target_params: TensorDictBase | None = None,
    ) -> TensorDictBase:
        """Writes ``value_target``, ``advantage`` (target minus ``Q(z_c, a_c)``) and ``horizon``.

        ``Q(z_c, a_c)`` is read from the value key if present, else computed with the critic of
        ``value_network`` (with ``params`` if given).
        """
        keys = self.tensor_keys
        if params is not None and target_params is None:
            target_params = params.detach()
        value = tensordict.get(keys.value, None)
        if value is None:
            td = tensordict.select(*self.critic.in_keys, strict=False).copy()
            with torch.no_grad(), self._loaded(params):
                value = self.critic(td).get(keys.value)
        value_target = self.value_estimate(tensordict, target_params=target_params)
        tensordict.set(keys.advantage, value_target - value)
        tensordict.set(keys.value_target, value_target)
        return tensordict


class MultiStepDDPGLoss(DDPGLoss):
    """A :class:`~torchrl.objectives.DDPGLoss` whose critic loss sums eq. (19) over the imagined steps.

    With a :class:`MultiStepModelValueEstimator` as value estimator, ``loss_value`` is

    .. math::
        L_\\omega = \\mathbb{E}_{(z_c, a_c) \\sim \\mathcal{B}}
                    \\sum_{n=0}^{N-1} \\lVert Q_\\omega(z_{c+n}, a_{c+n}) - y_{c+n} \\rVert^2

    per agent: the per-step distances are summed over ``n < N`` of each sample (not averaged,
    as in the paper) and then reduced over the batch and agents with ``reduction``. Step 0 uses
    the real ``(z_c, a_c)``; steps ``n >= 1`` the imagined states and the policy's actions, which
    are detached, so only the critic receives gradients. An agent whose real step terminated
    contributes its step-0 term only (nothing is imagined past a real termination).

    The step-0 term is the stock :meth:`DDPGLoss.loss_value <torchrl.objectives.DDPGLoss>`,
    whose target ``y_c`` comes from the estimator's ``value_estimate``; the terms ``n >= 1`` are
    added from the rollout that call left in :attr:`MultiStepModelValueEstimator.last_rollout`.
    Hence ``td_error`` (the replay priority), ``pred_value`` and ``target_value`` refer to step 0,
    as in the stock loss; the output also has ``horizon_mean``. With any other value estimator the
    loss is the stock :class:`~torchrl.objectives.DDPGLoss`.

    Unlike the stock loss, :meth:`make_value_estimator` forwards the loss's keys to an estimator
    given as an instance, so ``set_keys`` and ``make_value_estimator`` can come in any order.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.modules import MultiAgentMLP
        >>> from torchrl_ctfde.modules import ObservationRewardModel
        >>> n, d, k, B = 3, 4, 2, 8
        >>> actor = TensorDictModule(
        ...     MultiAgentMLP(d, k, n, centralized=False, share_params=True, depth=1, num_cells=8),
        ...     in_keys=[("agents", "observation")], out_keys=[("agents", "action")])
        >>> critic = TensorDictModule(
        ...     MultiAgentMLP(d + k, 1, n, centralized=True, share_params=True, depth=1, num_cells=8),
        ...     in_keys=[("agents", "observation"), ("agents", "action")],
        ...     out_keys=[("agents", "state_action_value")])
        >>> loss = MultiStepDDPGLoss(actor, critic, delay_value=True)
        >>> _ = loss.make_value_estimator(MultiStepModelValueEstimator(
        ...     gamma=0.99, value_network=loss.actor_critic,
        ...     world_model=ObservationRewardModel(n, d, k, num_cells=(16,)), horizon=3))
        >>> loss.set_keys(state_action_value=("agents", "state_action_value"),
        ...     reward=("agents", "reward"), done=("agents", "done"),
        ...     terminated=("agents", "terminated"))
        >>> data = TensorDict({
        ...     "agents": {"observation": torch.randn(B, n, d), "action": torch.randn(B, n, k)},
        ...     "next": {"agents": {"observation": torch.randn(B, n, d),
        ...         "reward": torch.randn(B, n, 1), "done": torch.zeros(B, n, 1, dtype=torch.bool),
        ...         "terminated": torch.zeros(B, n, 1, dtype=torch.bool)}},
        ... }, batch_size=[B])
        >>> out = loss(data)
        >>> out["horizon_mean"]
        tensor(3.)
        >>> (out["loss_value"] + out["loss_actor"]).backward()
    """

    out_keys = [*DDPGLoss.out_keys, "horizon_mean"]

    def make_value_estimator(self, value_type=None, **hyperparams):
        super().make_value_estimator(value_type, **hyperparams)
        estimator = self._value_estimator
        if isinstance(estimator, MultiStepModelValueEstimator):
            # forward only the keys set on this loss, so that the stock single-agent defaults
            # never overwrite the estimator's multi-agent ones
            defaults, current = self.default_keys(), self.tensor_keys
            names = {"value": "state_action_value", "reward": "reward", "done": "done",
                     "terminated": "terminated"}
            estimator.set_keys(**{
                ours: getattr(current, name) for ours, name in names.items()
                if getattr(current, name) != getattr(defaults, name)
            })
        return self

    def loss_value(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        # the stock loss is the n = 0 term: its target y_c comes from estimator.value_estimate
        loss_value, metadata = super().loss_value(tensordict)
        estimator = self.value_estimator
        if not isinstance(estimator, MultiStepModelValueEstimator):
            return loss_value, metadata
        keys = estimator.tensor_keys
        rollout, estimator.last_rollout = estimator.last_rollout, None
        metadata["horizon_mean"] = rollout.get(keys.horizon).float().mean()
        imagined = rollout.get("imagined")[..., 1:]  # the imagined steps n >= 1
        if imagined.batch_size[-1] == 0:
            # N = 1 for the whole batch: no imagined term, and no critic call on an empty step dim
            return loss_value, metadata
        td_in = imagined.select(*self.value_network.in_keys, strict=False)
        with self.value_network_params.to_module(self.value_network, preserve_module_state=False):
            self.value_network(td_in)
        per_step = distance_loss(
            td_in.get(self.tensor_keys.state_action_value), imagined.get(keys.value_target),
            loss_function=self.loss_function,
        ).squeeze(-1)
        per_step = torch.where(imagined.get(keys.mask).squeeze(-1), per_step, torch.zeros_like(per_step))
        weights = self._maybe_get_priority_weight(tensordict)
        loss_value = loss_value + self._reduce_loss(
            per_step.sum(tensordict.batch_dims), tensordict=tensordict, weights=weights
        )
        self._clear_weakrefs(tensordict, "value_network_params")
        return loss_value, metadata
