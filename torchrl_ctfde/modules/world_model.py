"""Joint-observation world model of the MPC-based MARL method (paper section IV-C).

The virtual environment model has two networks over the *joint* observation and action of all
agents: the observation-transition net ``O_lambda(z, a) -> z_hat'`` and the reward net
``R_mu(z, a) -> r_hat``. Both flatten the agent dimension on input and reshape their output back
to the per-agent layout of TorchRL's multi-agent envs (``[*B, n_agents, obs_dim]`` and
``[*B, n_agents, reward_dim]``).
"""
from __future__ import annotations

import functools
from collections.abc import Sequence

import torch
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from tensordict.utils import NestedKey, unravel_key
from torch import nn
from torchrl.modules import MLP, WorldModelWrapper

from torchrl_ctfde.validation import check_int, require

__all__ = ["JointMLP", "ObservationRewardModel", "world_model_keys"]


class JointMLP(nn.Module):
    """An MLP over the joint (flattened) observation and action of all agents.

    Reads ``observation`` ``[*B, n_agents, observation_dim]`` and ``action``
    ``[*B, n_agents, action_dim]``, concatenates their flattened agent dimensions into one joint
    input ``[*B, n_agents * (observation_dim + action_dim)]`` and returns
    ``[*B, n_agents, out_dim]``.

    Args:
        n_agents (int): number of agents.
        observation_dim (int): per-agent observation size.
        action_dim (int): per-agent action size.
        out_dim (int): per-agent output size.

    Keyword Args:
        num_cells (sequence of int): hidden widths. Defaults to ``(512, 512)`` (the authors').
        activation_class (type): hidden activation. Defaults to :class:`torch.nn.ReLU`.
        residual (bool): if ``True`` the output is added to the input observation, i.e. the net
            predicts the change ``z' - z`` (requires ``out_dim == observation_dim``).
            Defaults to ``False``.
        device (torch.device, optional): parameter device.

    Examples:
        >>> import torch
        >>> net = JointMLP(3, 4, 2, 1, num_cells=(8,))
        >>> net(torch.randn(5, 3, 4), torch.randn(5, 3, 2)).shape
        torch.Size([5, 3, 1])
    """

    def __init__(
        self,
        n_agents: int,
        observation_dim: int,
        action_dim: int,
        out_dim: int,
        *,
        num_cells: Sequence[int] = (512, 512),
        activation_class: type[nn.Module] = nn.ReLU,
        residual: bool = False,
        device: torch.device | str | None = None,
    ) -> None:
        super().__init__()
        self.n_agents = check_int("n_agents", n_agents)
        self.observation_dim = check_int("observation_dim", observation_dim)
        self.action_dim = check_int("action_dim", action_dim)
        self.out_dim = check_int("out_dim", out_dim)
        num_cells = tuple(num_cells)
        for width in num_cells:
            check_int("num_cells", width)
        require(not residual or out_dim == observation_dim, "out_dim",
                f"observation_dim ({observation_dim}) with residual=True", out_dim)
        self.residual = residual
        self.net = MLP(
            in_features=n_agents * (observation_dim + action_dim),
            out_features=n_agents * out_dim,
            num_cells=list(num_cells),
            depth=len(num_cells),
            activation_class=activation_class,
            device=device,
        )

    def _check(self, tensor: torch.Tensor, dim: int, name: str) -> None:
        if tensor.ndim < 2 or tuple(tensor.shape[-2:]) != (self.n_agents, dim):
            raise ValueError(
                f"{name} must have shape [*B, n_agents={self.n_agents}, {dim}], got "
                f"{tuple(tensor.shape)}."
            )

    def forward(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        self._check(observation, self.observation_dim, "observation")
        self._check(action, self.action_dim, "action")
        batch = observation.shape[:-2]
        if action.shape[:-2] != batch:
            action = action.expand(*batch, *action.shape[-2:])
        joint = torch.cat(
            [observation.reshape(*batch, -1), action.reshape(*batch, -1).to(observation.dtype)],
            -1,
        )
        out = self.net(joint).reshape(*batch, self.n_agents, self.out_dim)
        return observation + out if self.residual else out


class ObservationRewardModel(WorldModelWrapper):
    """Joint world model ``(O_lambda, R_mu)`` as a TorchRL :class:`~torchrl.modules.WorldModelWrapper`.

    The first sub-module is the observation-transition net ``O_lambda(z, a) -> z_hat'``, the second
    the reward net ``R_mu(z, a) -> r_hat`` (paper eq. (21)). Both read the *current* joint
    observation and action; the reward net does not read the predicted next observation.

    ``O_lambda`` is residual by default: its MLP predicts the observation change and the module
    outputs ``z + delta``. This makes the identity transition the zero-initialised solution and
    keeps the regression target small; pass ``residual=False`` for a direct prediction.

    Contract used by :class:`~torchrl_ctfde.objectives.ObservationRewardModelLoss` and
    :class:`~torchrl_ctfde.objectives.MultiStepModelValueEstimator` (any TensorDict module with it
    can stand in for this class, e.g. known dynamics in tests): ``in_keys`` are
    ``[observation_key, action_key]`` and ``out_keys`` are ``[next_observation_key, reward_key]``,
    in that order.

    Args:
        n_agents (int): number of agents (size of the agent dimension).
        observation_dim (int): per-agent observation size.
        action_dim (int): per-agent action size.

    Keyword Args:
        num_cells (sequence of int): hidden widths of both nets. Defaults to ``(512, 512)``.
        reward_num_cells (sequence of int, optional): hidden widths of ``R_mu`` if different.
        activation_class (type): hidden activation. Defaults to :class:`torch.nn.ReLU`.
        residual (bool): predict the observation change (see above). Defaults to ``True``.
        reward_dim (int): per-agent reward size. Defaults to ``1``.
        observation_key (NestedKey): input observation. Defaults to ``("agents", "observation")``.
        action_key (NestedKey): input action. Defaults to ``("agents", "action")``.
        next_observation_key (NestedKey): where ``z_hat'`` is written.
            Defaults to ``("next", "agents", "observation")``.
        reward_key (NestedKey): where ``r_hat`` is written. Defaults to ``("next", "agents", "reward")``.
        device (torch.device, optional): parameter device.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> wm = ObservationRewardModel(n_agents=3, observation_dim=4, action_dim=2, num_cells=(16, 16))
        >>> td = TensorDict(
        ...     {"agents": {"observation": torch.randn(5, 3, 4), "action": torch.randn(5, 3, 2)}},
        ...     batch_size=[5],
        ... )
        >>> td = wm(td)
        >>> td["next", "agents", "observation"].shape, td["next", "agents", "reward"].shape
        (torch.Size([5, 3, 4]), torch.Size([5, 3, 1]))
    """

    def __init__(
        self,
        n_agents: int,
        observation_dim: int,
        action_dim: int,
        *,
        num_cells: Sequence[int] = (512, 512),
        reward_num_cells: Sequence[int] | None = None,
        activation_class: type[nn.Module] = nn.ReLU,
        residual: bool = True,
        reward_dim: int = 1,
        observation_key: NestedKey = ("agents", "observation"),
        action_key: NestedKey = ("agents", "action"),
        next_observation_key: NestedKey = ("next", "agents", "observation"),
        reward_key: NestedKey = ("next", "agents", "reward"),
        device: torch.device | str | None = None,
    ) -> None:
        observation_key = unravel_key(observation_key)
        action_key = unravel_key(action_key)
        next_observation_key = unravel_key(next_observation_key)
        reward_key = unravel_key(reward_key)
        # TensorDictSequential runs O_lambda first: R_mu must still see the current observation.
        require(next_observation_key not in (observation_key, action_key), "next_observation_key",
                "different from observation_key and action_key", next_observation_key)
        require(reward_key not in (observation_key, action_key, next_observation_key), "reward_key",
                "different from observation_key, action_key and next_observation_key", reward_key)
        net = functools.partial(JointMLP, n_agents, observation_dim, action_dim,
                                activation_class=activation_class, device=device)
        in_keys = [observation_key, action_key]
        super().__init__(
            TensorDictModule(net(observation_dim, num_cells=num_cells, residual=residual),
                             in_keys=in_keys, out_keys=[next_observation_key]),
            TensorDictModule(net(reward_dim, num_cells=num_cells if reward_num_cells is None else reward_num_cells),
                             in_keys=in_keys, out_keys=[reward_key]),
        )
        self.n_agents = n_agents
        self.observation_dim = observation_dim
        self.action_dim = action_dim
        self.reward_dim = reward_dim
        self.residual = residual

    @property
    def transition_network(self) -> JointMLP:
        """``O_lambda`` as a plain :class:`torch.nn.Module`."""
        return self.get_transition_model_operator().module

    @property
    def reward_network(self) -> JointMLP:
        """``R_mu`` as a plain :class:`torch.nn.Module`."""
        return self.get_reward_operator().module


def world_model_keys(
    world_model: TensorDictModuleBase,
) -> tuple[NestedKey, NestedKey, NestedKey, NestedKey]:
    """Returns ``(observation, action, next_observation, reward)`` keys of a world model.

    The world model must have ``in_keys == [observation, action]`` and
    ``out_keys == [next_observation, reward]``, as :class:`ObservationRewardModel` has.

    Examples:
        >>> wm = ObservationRewardModel(2, 3, 1, num_cells=(4,))
        >>> world_model_keys(wm)[2]
        ('next', 'agents', 'observation')
    """
    in_keys = getattr(world_model, "in_keys", None)
    out_keys = getattr(world_model, "out_keys", None)
    if in_keys is None or out_keys is None or len(in_keys) != 2 or len(out_keys) != 2:
        raise ValueError(
            "world_model must be a TensorDict module with in_keys [observation, action] and "
            "out_keys [next_observation, reward] (e.g. torchrl_ctfde.modules.ObservationRewardModel), got "
            f"in_keys={in_keys} and out_keys={out_keys}."
        )
    return (
        unravel_key(in_keys[0]),
        unravel_key(in_keys[1]),
        unravel_key(out_keys[0]),
        unravel_key(out_keys[1]),
    )
