"""World-model loss of the MPC-based MARL method: ``L_lambda``, ``L_mu`` (eq. (21)) and ``F`` (22)."""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.objectives.common import LossModule
from torchrl.objectives.utils import distance_loss

from torchrl_ctfde.modules.world_model import ObservationRewardModel, world_model_keys
from torchrl_ctfde.validation import check_choice, check_number

__all__ = [
    "ObservationRewardModelLoss", "get_transition", "model_prediction", "per_sample_model_error",
    "transition_keys",
]


def transition_keys(keys) -> list[NestedKey]:
    """The keys of a real transition ``(z_c, a_c, z_{c+1}, r_c)``.

    ``keys.observation``, ``keys.action``, ``("next", keys.observation)`` and
    ``("next", keys.reward)``, for the ``tensor_keys`` of a loss or value estimator.
    """
    return [unravel_key(key) for key in
            (keys.observation, keys.action, ("next", keys.observation), ("next", keys.reward))]


def get_transition(tensordict: TensorDictBase, keys) -> list[torch.Tensor]:
    """The entries at :func:`transition_keys`, raising a :class:`KeyError` that names a missing key."""
    entries = {key: tensordict.get(key, None) for key in transition_keys(keys)}
    for key, value in entries.items():
        if value is None:
            raise KeyError(
                f"key {key!r} not found in the tensordict; configure the keys with set_keys(...)."
            )
    return list(entries.values())


def model_prediction(
    world_model: TensorDictModuleBase,
    observation: torch.Tensor,
    action: torch.Tensor,
    batch_size: torch.Size,
    *,
    reward_shape: torch.Size | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Runs ``world_model`` on ``(observation, action)`` and returns ``(z_hat', r_hat)``.

    The inputs are written under the world model's own in-keys in a fresh tensordict, so the
    caller's data is never touched. Raises a :class:`ValueError` naming ``world_model`` when the
    predicted observation does not have the observation's shape (or the predicted reward does not
    have ``reward_shape``).

    Examples:
        >>> import torch
        >>> from torchrl_ctfde.modules import ObservationRewardModel
        >>> wm = ObservationRewardModel(2, 3, 1, num_cells=(4,))
        >>> z, r = model_prediction(wm, torch.zeros(5, 2, 3), torch.zeros(5, 2, 1), torch.Size([5]))
        >>> z.shape, r.shape
        (torch.Size([5, 2, 3]), torch.Size([5, 2, 1]))
    """
    obs_key, action_key, next_obs_key, reward_key = world_model_keys(world_model)
    if isinstance(world_model, ObservationRewardModel):
        for name, tensor, dim in (
            ("observation", observation, world_model.observation_dim),
            ("action", action, world_model.action_dim),
        ):
            if tuple(tensor.shape[-2:]) != (world_model.n_agents, dim):
                raise ValueError(
                    f"world_model expects {name}s of shape [*B, {world_model.n_agents}, {dim}] but "
                    f"the {name} has shape {tuple(tensor.shape)}: the world model does not match "
                    f"the {name} spec."
                )
    td = TensorDict({obs_key: observation, action_key: action}, batch_size=batch_size)
    td = world_model(td)
    next_obs = td.get(next_obs_key, None)
    reward = td.get(reward_key, None)
    if next_obs is None or reward is None:
        raise ValueError(
            f"world_model did not write {next_obs_key!r} and {reward_key!r} (its out_keys)."
        )
    if next_obs.shape != observation.shape:
        raise ValueError(
            f"world_model predicts observations of shape {tuple(next_obs.shape)} but the "
            f"observation has shape {tuple(observation.shape)}: the world model does not match the "
            "observation spec."
        )
    if reward_shape is not None and reward.shape != reward_shape:
        raise ValueError(
            f"world_model predicts rewards of shape {tuple(reward.shape)} but the reward has shape "
            f"{tuple(reward_shape)}: the world model does not match the reward spec."
        )
    return next_obs, reward


def _per_sample(error: torch.Tensor, batch_dims: int) -> torch.Tensor:
    # eq. (21): the squared Euclidean norm of the joint (all agents, all features) error of a
    # sample, a sum, not a mean: on this scale eq. (23) adapts N (N < 5 needs F >= 1.52)
    return error.reshape(*error.shape[:batch_dims], -1).sum(-1)


def per_sample_model_error(
    world_model: TensorDictModuleBase,
    observation: torch.Tensor,
    action: torch.Tensor,
    next_observation: torch.Tensor,
    reward: torch.Tensor,
    batch_size: torch.Size,
    *,
    eps1: float = 0.25,
    loss_function: str = "l2",
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-sample ``(F, L_lambda, L_mu)`` of eqs. (21) and (22), each of shape ``batch_size``.

    ``L_lambda`` and ``L_mu`` are the distances between prediction and target summed over the
    agents and features of one sample (with ``"l2"``, the squared Euclidean norm of the joint
    observation and reward errors, eq. (21)); ``F = eps1 * L_lambda + (1 - eps1) * L_mu``.

    Examples:
        >>> import torch
        >>> from torchrl_ctfde.modules import ObservationRewardModel
        >>> wm = ObservationRewardModel(2, 3, 1, num_cells=(4,))
        >>> f, l_obs, l_rew = per_sample_model_error(
        ...     wm, torch.zeros(5, 2, 3), torch.zeros(5, 2, 1), torch.zeros(5, 2, 3),
        ...     torch.zeros(5, 2, 1), torch.Size([5]))
        >>> f.shape
        torch.Size([5])
    """
    eps1 = check_number("eps1", eps1, 0, 1)
    pred_obs, pred_reward = model_prediction(
        world_model, observation, action, batch_size, reward_shape=reward.shape
    )
    if next_observation.shape != pred_obs.shape:
        raise ValueError(
            f"next observation has shape {tuple(next_observation.shape)}, expected "
            f"{tuple(pred_obs.shape)}."
        )
    l_obs, l_rew = (
        _per_sample(distance_loss(pred, target.to(pred.dtype), loss_function), len(batch_size))
        for pred, target in ((pred_obs, next_observation), (pred_reward, reward))
    )
    return eps1 * l_obs + (1.0 - eps1) * l_rew, l_obs, l_rew


class ObservationRewardModelLoss(LossModule):
    """Loss of the joint world model: ``L_lambda``, ``L_mu`` (eq. (21)) and the model error ``F`` (22).

    On a batch of real transitions ``(z_c, a_c, r_c, z_{c+1})`` the world model predicts
    ``z_hat_{c+1}, r_hat_c``; ``loss_observation`` is the distance between ``z_hat_{c+1}`` and
    ``z_{c+1}``, ``loss_reward`` between ``r_hat_c`` and ``r_c``. Each is first summed over the
    agents and features of a sample (the per-sample errors: with ``"l2"`` the squared Euclidean
    norms of the joint errors, eq. (21)), then reduced over the batch with ``reduction``
    (``"mean"``: the paper's expectation over the batch). The output
    also holds ``model_error``, the batch reduction of the per-sample
    ``F = eps1 L_lambda + (1 - eps1) L_mu`` (detached, for logging); :meth:`model_error` returns
    the per-sample ``F`` itself.

    Unlike :class:`torchrl.objectives.WorldModelLoss` (reward / done / latent heads of a latent
    world model), this loss regresses the observation itself, and the world model is run on a
    fresh tensordict holding only its inputs, so the ground truth under ``"next"`` is never
    overwritten and the input tensordict is left unchanged.

    Args:
        world_model (TensorDictModuleBase): a :class:`~torchrl_ctfde.modules.ObservationRewardModel` or any
            module with ``in_keys == [observation, action]`` and
            ``out_keys == [next_observation, reward]``.

    Keyword Args:
        eps1 (float): weighting factor of eq. (22), in ``[0, 1]``. Defaults to ``0.25``.
        loss_function (str): ``"l2"`` (the paper), ``"l1"`` or ``"smooth_l1"``. Defaults to ``"l2"``.
        reduction (str): ``"none"`` | ``"mean"`` | ``"sum"`` over the batch. Defaults to ``"mean"``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_ctfde.modules import ObservationRewardModel
        >>> wm = ObservationRewardModel(n_agents=3, observation_dim=4, action_dim=2, num_cells=(16,))
        >>> loss = ObservationRewardModelLoss(wm)
        >>> td = TensorDict({
        ...     "agents": {"observation": torch.randn(8, 3, 4), "action": torch.randn(8, 3, 2)},
        ...     "next": {"agents": {"observation": torch.randn(8, 3, 4), "reward": torch.randn(8, 3, 1)}},
        ... }, batch_size=[8])
        >>> out = loss(td)
        >>> sorted(out.keys())
        ['loss_observation', 'loss_reward', 'model_error']
        >>> (out["loss_observation"] + out["loss_reward"]).backward()
        >>> loss.model_error(td).shape
        torch.Size([8])
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys.

        Attributes:
            observation (NestedKey): current joint observation ``z_c``; the target ``z_{c+1}`` is
                read at ``("next", observation)``. Defaults to ``("agents", "observation")``.
            action (NestedKey): joint action ``a_c``. Defaults to ``("agents", "action")``.
            reward (NestedKey): the target reward is read at ``("next", reward)``.
                Defaults to ``("agents", "reward")``.
        """

        observation: NestedKey = ("agents", "observation")
        action: NestedKey = ("agents", "action")
        reward: NestedKey = ("agents", "reward")

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_observation", "loss_reward", "model_error"]

    def __init__(
        self,
        world_model: TensorDictModuleBase,
        *,
        eps1: float = 0.25,
        loss_function: str = "l2",
        reduction: str | None = None,
    ) -> None:
        super().__init__()
        world_model_keys(world_model)  # validates the in/out-key contract
        self.world_model = world_model
        self.eps1 = check_number("eps1", eps1, 0, 1)
        self.loss_function = check_choice("loss_function", loss_function, ("l2", "l1", "smooth_l1"))
        self.reduction = check_choice("reduction", "mean" if reduction is None else reduction,
                                      ("none", "mean", "sum"))

    @property
    def in_keys(self) -> list[NestedKey]:
        return transition_keys(self.tensor_keys)

    def _errors(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        return per_sample_model_error(
            self.world_model, *get_transition(tensordict, self.tensor_keys), tensordict.batch_size,
            eps1=self.eps1, loss_function=self.loss_function,
        )

    def model_error(self, tensordict: TensorDictBase) -> torch.Tensor:
        """Per-sample model error ``F`` of eq. (22), of shape ``tensordict.batch_size``.

        Differentiable with respect to the world-model parameters unless called under
        :func:`torch.no_grad`.
        """
        return self._errors(tensordict)[0]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Computes ``loss_observation``, ``loss_reward`` and ``model_error`` on a batch of real transitions.

        Args:
            tensordict (TensorDictBase): transitions with the observation, the action and, under
                ``"next"``, the next observation and the reward.

        Returns:
            a tensordict with no batch dimension (or the input's batch size if
            ``reduction="none"``).
        """
        error, l_obs, l_rew = self._errors(tensordict)
        loss_observation = self._reduce_loss(l_obs, tensordict=tensordict)
        loss_reward = self._reduce_loss(l_rew, tensordict=tensordict)
        model_error = self._reduce_loss(error.detach(), tensordict=tensordict)
        return TensorDict(
            {
                "loss_observation": loss_observation,
                "loss_reward": loss_reward,
                "model_error": model_error,
            },
            batch_size=loss_observation.shape if self.reduction == "none" else [],
        )
