"""Actor and critic builders for MADDPG-style training on ``UAVPathfindingEnv``.

* The actor is decentralised with parameters shared by all UAVs: one MLP applied to each UAV's
  (possibly mean-field-extended) observation, a ``tanh`` squashed into the action box. It has no
  notion of the number of agents, so a policy trained on 6 UAVs runs on 8, 12 or 48.
* The MADDPG critic is centralised (``MultiAgentMLP(centralised=True)``): each UAV's Q-value sees the
  joint observation and action. The Dec-DDPG critic is local (``centralised=False``).
"""
from __future__ import annotations

from typing import Sequence

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.data import Bounded
from torchrl.modules import MLP, MultiAgentMLP, TanhModule

from torchrl_ctfde.envs.uav_env import ACTION_HIGH, ACTION_LOW

__all__ = ["ConcatLastDim", "make_actor", "make_critic"]


class ConcatLastDim(nn.Module):
    """Concatenates its inputs along the last dim (a picklable stand-in for a lambda)."""

    def forward(self, *tensors: torch.Tensor) -> torch.Tensor:
        return torch.cat(tensors, dim=-1)


def make_actor(
    observation_dim: int,
    *,
    action_dim: int = 3,
    num_cells: Sequence[int] = (256, 256),
    action_low: float = ACTION_LOW,
    action_high: float = ACTION_HIGH,
    observation_key=("agents", "observation"),
    action_key=("agents", "action"),
    device: torch.device | str = "cpu",
) -> TensorDictSequential:
    """Shared-parameter decentralised deterministic actor ``a^i = pi(z^i)``.

    Args:
        observation_dim: size of the per-agent observation's last dim.
        action_dim: size of the action (3: ``psi, theta, phi``).
        num_cells: hidden widths (the authors: 256-256).
        action_low, action_high: the action box the ``tanh`` output is scaled to.
        observation_key, action_key: where to read and write.
        device: parameters' device.

    Examples:
        >>> import torch
        >>> from torchrl_ctfde.envs import UAVPathfindingEnv
        >>> from torchrl_ctfde.modules import make_actor
        >>> env = UAVPathfindingEnv(num_envs=2, n_uavs=6, seed=0)
        >>> actor = make_actor(env.observation_dim)
        >>> a = actor(env.reset())["agents", "action"]
        >>> a.shape, bool((a >= 0.1).all() and (a <= 3.0).all())
        (torch.Size([2, 6, 3]), True)
        >>> big = UAVPathfindingEnv(num_envs=1, n_uavs=12, seed=0)  # same weights, twice the UAVs
        >>> actor(big.reset())["agents", "action"].shape
        torch.Size([1, 12, 3])
    """
    head_key = action_key[:-1] + ("action_preactivation",) if isinstance(action_key, tuple) else "action_preactivation"
    mlp = MLP(
        in_features=observation_dim,
        out_features=action_dim,
        num_cells=list(num_cells),
        activation_class=nn.ReLU,
        device=device,
    )
    # DDPG's small output layer: the untrained actor plans with the box mid-point (the fixed-IFDS
    # baseline) and its tanh starts far from saturation
    with torch.no_grad():
        mlp[-1].weight.mul_(1e-2)
        mlp[-1].bias.zero_()
    spec = Bounded(action_low, action_high, shape=(action_dim,), device=device)
    return TensorDictSequential(
        TensorDictModule(mlp, in_keys=[observation_key], out_keys=[head_key]),
        TanhModule(in_keys=[head_key], out_keys=[action_key], spec=spec),
    )


def make_critic(
    observation_dim: int,
    n_agents: int,
    *,
    centralised: bool = True,
    action_dim: int = 3,
    num_cells: Sequence[int] = (512, 512),
    share_params: bool = True,
    observation_key=("agents", "observation"),
    action_key=("agents", "action"),
    value_key=("agents", "state_action_value"),
    device: torch.device | str = "cpu",
) -> TensorDictSequential:
    """Q-network ``Q^i(z, a)`` writing one value per agent.

    Args:
        observation_dim: per-agent observation size.
        n_agents: number of agents (the centralised critic's input is the joint of all agents).
        centralised: MADDPG's centralised critic (joint observation and action) or, with
            ``False``, a local critic of each UAV's own observation and action (Dec-DDPG).
        action_dim: per-agent action size.
        num_cells: hidden widths (the authors' centralised critic: 512-512).
        share_params: one critic for all agents (``True``) or one per agent.
        observation_key, action_key, value_key: TensorDict keys.
        device: parameters' device.

    Examples:
        >>> from torchrl_ctfde.envs import UAVPathfindingEnv
        >>> from torchrl_ctfde.modules import make_actor, make_critic
        >>> env = UAVPathfindingEnv(num_envs=4, n_uavs=6, seed=0)
        >>> actor, critic = make_actor(env.observation_dim), make_critic(env.observation_dim, 6)
        >>> critic(actor(env.reset()))["agents", "state_action_value"].shape
        torch.Size([4, 6, 1])
    """
    prefix = value_key[:-1] if isinstance(value_key, tuple) else ()
    joint_key = prefix + ("observation_action",)
    net = MultiAgentMLP(
        n_agent_inputs=observation_dim + action_dim,
        n_agent_outputs=1,
        n_agents=n_agents,
        centralised=centralised,
        share_params=share_params,
        depth=len(num_cells),
        num_cells=list(num_cells),
        activation_class=nn.ReLU,
        device=device,
    )
    return TensorDictSequential(
        TensorDictModule(ConcatLastDim(), in_keys=[observation_key, action_key], out_keys=[joint_key]),
        TensorDictModule(net, in_keys=[joint_key], out_keys=[value_key]),
    )
