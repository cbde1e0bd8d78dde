"""Actor and critic builders for MADDPG-style training on ``UAVPathfindingEnv``.

* The actor is decentralised with parameters shared by all UAVs: one MLP applied to each UAV's
  (possibly mean-field-extended) observation, a ``tanh`` squashed into the action box. It has no
  notion of the number of agents, so a policy trained on 6 UAVs runs on 8, 12 or 48.
* The MADDPG critic is centralised and per agent (eq. 17-18): ``Q^i(z, a)`` sees the joint
  observation and action and gives each UAV its own value, so UAVs with different rewards get
  different values of the same joint state. By default one network serves every UAV on an
  agent-centric joint input: UAV ``i`` reads ``(z^i, a^i, z^{i+1}, a^{i+1}, ...)``, the joint
  vector rolled so that its own part comes first (the agent-identifying input), which shares the
  critic's data across UAVs; ``share_params=False`` gives one network per UAV on the plain joint
  input (TorchRL's ``MultiAgentMLP(centralised=True, share_params=False)``). The Dec-DDPG critic
  is local (``centralised=False``, one network shared by the UAVs, each on its own observation and
  action).
"""
from __future__ import annotations

from typing import Sequence

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.data import Bounded
from torchrl.modules import MLP, MultiAgentMLP, TanhModule, ValueOperator

from torchrl_ctfde.envs.uav_env import ACTION_HIGH, ACTION_LOW
from torchrl_ctfde.modules.shield import ProximityShield

__all__ = ["AgentCentricMLP", "ResidualHead", "make_actor", "make_critic", "start_actor_at", "unshielded"]


class ResidualHead(nn.Module):
    """``clamp(a0 + r tanh(h), low, high)``: an action that starts at ``a0`` and moves at most ``r`` from it.

    The actor head for a policy learned around a reference action, e.g. the tuned constant
    ``(0.825, 3, 3)``: with ``h = 0`` it flies ``a0`` exactly, bounds included, which a ``tanh``
    over the whole box cannot (its output never reaches a bound).

    Args:
        center: the reference action ``a0`` (inside the box, bounds included).
        scale: the largest move ``r`` from it, in action units.
        low, high: the action box.

    Examples:
        >>> import torch
        >>> head = ResidualHead([0.825, 3.0, 3.0], 0.75, 0.1, 3.0)
        >>> head(torch.zeros(2, 3))[0].tolist()
        [0.824999988079071, 3.0, 3.0]
        >>> head(torch.full((1, 3), 50.0)).tolist()
        [[1.5750000476837158, 3.0, 3.0]]
    """

    def __init__(self, center: Sequence[float], scale: float, low: float, high: float):
        super().__init__()
        self.register_buffer("center", torch.as_tensor(center, dtype=torch.float32))
        self.scale, self.low, self.high = float(scale), float(low), float(high)

    def forward(self, pre: torch.Tensor) -> torch.Tensor:
        return (self.center + self.scale * torch.tanh(pre)).clamp(self.low, self.high)


class AgentCentricMLP(MultiAgentMLP):
    """A shared-parameter :class:`~torchrl.modules.MultiAgentMLP` that gives each agent its own value of the joint input.

    Row ``i`` of the network's input is ``(x^i, x^{i+1}, ..., x^{n-1}, x^0, ..., x^{i-1})``, the
    concatenated per-agent inputs rolled to start at agent ``i``: every agent sees the whole joint
    input, its own part first, so one network gives each agent its own value. The other agents'
    parts of row ``i`` are detached: gradients reach agent ``i``'s input only through its own
    value ``Q^i``, so the actor of a DDPG loss on these values follows MADDPG's
    ``grad_{a^i} Q^i(z, a)`` (eq. 18), not the sum of every agent's value. The network's own
    parameters get their gradients as usual.

    Args:
        n_agent_inputs: size of one agent's input (its observation and action).
        n_agent_outputs, n_agents, **kwargs: as :class:`~torchrl.modules.MultiAgentMLP`.

    Examples:
        >>> import torch
        >>> net = AgentCentricMLP(4, 1, 3, depth=1, num_cells=8)
        >>> net(torch.randn(2, 3, 1), torch.randn(2, 3, 3)).shape
        torch.Size([2, 3, 1])
        >>> AgentCentricMLP.joint(torch.arange(3.0).reshape(1, 3, 1))[0].tolist()
        [[0.0, 1.0, 2.0], [1.0, 2.0, 0.0], [2.0, 0.0, 1.0]]
    """

    def __init__(self, n_agent_inputs: int, n_agent_outputs: int, n_agents: int, **kwargs):
        super().__init__(n_agent_inputs * n_agents, n_agent_outputs, n_agents, centralized=False, share_params=True,
                         **kwargs)

    @staticmethod
    def joint(x: torch.Tensor) -> torch.Tensor:
        """``[*B, n, d]`` per-agent inputs to ``[*B, n, n d]`` agent-centric joint inputs."""
        n = x.shape[-2]
        index = (torch.arange(n, device=x.device).unsqueeze(-1) + torch.arange(n, device=x.device)) % n
        others = x.detach()[..., index[:, 1:], :]  # [*B, n, n - 1, d]
        return torch.cat([x.unsqueeze(-2), others], -2).flatten(-2)

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        return super().forward(self.joint(torch.cat(inputs, dim=-1)))


def make_actor(
    observation_dim: int,
    *,
    action_dim: int = 3,
    num_cells: Sequence[int] = (256, 256),
    action_low: float = ACTION_LOW,
    action_high: float = ACTION_HIGH,
    action_center: Sequence[float] | None = None,
    residual_scale: float = 0.75,
    shield_radius: float = 0.0,
    observation_key=("agents", "observation"),
    action_key=("agents", "action"),
    position_key=("agents", "position"),
    device: torch.device | str = "cpu",
) -> TensorDictSequential:
    """Shared-parameter decentralised deterministic actor ``a^i = pi(z^i)``.

    Args:
        observation_dim: size of the per-agent observation's last dim.
        action_dim: size of the action (3: ``psi, theta, phi``).
        num_cells: hidden widths (the authors: 256-256; ``[]``: a linear map).
        action_low, action_high: the action box the ``tanh`` output is scaled to.
        action_center: ``None`` (a ``tanh`` over the box, starting at its mid-point) or a
            reference action ``a0``: the actor is then the residual
            ``clamp(a0 + residual_scale tanh(h(z)))`` (:class:`ResidualHead`), starting at ``a0``.
        residual_scale: the residual's largest move from ``action_center``.
        shield_radius: ``0`` (default) or, for a residual actor, the distance to the nearest
            other UAV under which a UAV flies ``action_center`` itself
            (:class:`~torchrl_ctfde.modules.shield.ProximityShield`, a third module that reads
            ``position_key``).
        observation_key, action_key: where to read and write.
        position_key: the UAVs' positions (read by the shield only).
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
    if action_center is not None:
        head = TensorDictModule(ResidualHead(action_center, residual_scale, action_low, action_high).to(device),
                                in_keys=[head_key], out_keys=[action_key])
    else:
        spec = Bounded(action_low, action_high, shape=(action_dim,), device=device)
        head = TanhModule(in_keys=[head_key], out_keys=[action_key], spec=spec)
    modules = [TensorDictModule(mlp, in_keys=[observation_key], out_keys=[head_key]), head]
    if shield_radius:
        if action_center is None:
            raise ValueError(f"make_actor: shield_radius={shield_radius!r} needs action_center (the action flown "
                             "near another UAV); got None.")
        modules.append(TensorDictModule(ProximityShield(action_center, shield_radius).to(device),
                                        in_keys=[action_key, position_key], out_keys=[action_key]))
    return TensorDictSequential(*modules)


def unshielded(actor: TensorDictSequential) -> TensorDictSequential:
    """``actor`` without its proximity shield (its network and head, observation in, action out).

    What a deployment exports: the shield needs the UAVs' positions, which the runtime applies
    itself (:meth:`~torchrl_ctfde.deploy.SwarmRuntime.shield`). An actor without a shield is
    returned as it is.

    Examples:
        >>> from torchrl_ctfde.modules.actor_critic import make_actor, unshielded
        >>> actor = make_actor(32, num_cells=[], action_center=[0.825, 3.0, 3.0], shield_radius=0.8)
        >>> actor.in_keys, unshielded(actor).in_keys
        ([('agents', 'observation'), ('agents', 'position')], [('agents', 'observation')])
    """
    modules = list(actor.module)
    if len(modules) > 2 and isinstance(modules[-1].module, ProximityShield):
        return TensorDictSequential(*modules[:-1])
    return actor


def make_critic(
    observation_dim: int,
    n_agents: int,
    *,
    centralised: bool = True,
    action_dim: int = 3,
    num_cells: Sequence[int] = (512, 512),
    share_params: bool = True,
    layer_norm: bool = False,
    observation_key=("agents", "observation"),
    action_key=("agents", "action"),
    value_key=("agents", "state_action_value"),
    device: torch.device | str = "cpu",
) -> ValueOperator:
    """Q-network ``Q^i(z, a)`` writing one value per agent.

    Args:
        observation_dim: per-agent observation size.
        n_agents: number of agents (the centralised critic's input is the joint of all agents).
        centralised: MADDPG's centralised critic (joint observation and action) or, with
            ``False``, a local critic of each UAV's own observation and action (Dec-DDPG).
        action_dim: per-agent action size.
        num_cells: hidden widths (the authors' centralised critic: 512-512).
        share_params: one critic for all agents (``True``: for the centralised critic, on the
            agent-centric joint input of :class:`AgentCentricMLP`) or one per agent (``False``).
        layer_norm: a ``LayerNorm`` after each hidden layer (steadier value regression at many
            updates per frame).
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
    kwargs = dict(n_agent_outputs=1, n_agents=n_agents, depth=len(num_cells), num_cells=list(num_cells),
                  activation_class=nn.ReLU, device=device)
    if layer_norm:
        kwargs.update(norm_class=nn.LayerNorm, norm_kwargs={"normalized_shape": int(num_cells[-1])})
    if centralised and share_params:
        net = AgentCentricMLP(observation_dim + action_dim, **kwargs)
    else:
        net = MultiAgentMLP(observation_dim + action_dim, centralized=centralised, share_params=share_params, **kwargs)
    return ValueOperator(net, in_keys=[observation_key, action_key], out_keys=[value_key])


@torch.no_grad()
def start_actor_at(actor: TensorDictSequential, action, margin: float = 0.05) -> torch.Tensor:
    """Sets the bias of the actor's output layer so that, with its small output weights, it plans ``action``.

    The action is first moved at least ``margin`` of the box width inside the box, so that the
    ``tanh`` is not saturated and gradients can move the actor off it.

    Args:
        actor: an actor of :func:`make_actor`.
        action: ``(psi, theta, phi)``.
        margin: fraction of the box width kept from each bound.

    Returns:
        the action the actor now starts at (for inputs that leave the hidden layers' output small).

    Examples:
        >>> import torch
        >>> from torchrl_ctfde.modules import make_actor
        >>> actor = make_actor(8, num_cells=[16])
        >>> start_actor_at(actor, [0.825, 3.0, 3.0]).tolist()
        [0.824999988079071, 2.8550000190734863, 2.8550000190734863]
    """
    if not isinstance(actor[1], TanhModule):
        raise ValueError("start_actor_at needs an actor with a tanh over the box; a residual actor (action_center) "
                         "already starts at its center.")
    mlp = actor[0].module
    spec = actor[1].spec[actor.out_keys[-1]]
    low, high = spec.space.low.to(mlp[-1].bias), spec.space.high.to(mlp[-1].bias)
    width = high - low
    target = torch.as_tensor(action, dtype=low.dtype).clamp(low + margin * width, high - margin * width)
    mlp[-1].bias.copy_(torch.atanh((target - low) / width * 2 - 1))
    return target
