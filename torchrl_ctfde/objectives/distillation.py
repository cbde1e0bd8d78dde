"""Distilling a planner into an actor: a weighted regression of the actor's action on the teacher's.

:class:`ActionDistillationLoss` is the loss of the planner-guided learner
(:mod:`torchrl_ctfde.training.lookahead_distillation`); :func:`teacher_labels` turns the
lookahead's candidate scores into labels and weights.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.objectives import LossModule

from torchrl_ctfde.envs.uav_env import ACTION_HIGH, ACTION_LOW
from torchrl_ctfde.validation import check_number

__all__ = ["ActionDistillationLoss", "teacher_labels"]


def teacher_labels(scores: torch.Tensor, actions: torch.Tensor, tie_tolerance: float = 1e-4):
    """The teacher's action per state and whether it is a label worth learning.

    A state is labelled with its best-scoring candidate (the first of equal maxima, the action
    the lookahead flies). It gets weight 0 when the best and second-best candidates score within
    ``tie_tolerance`` of each other: then the teacher has no preference between two actions (every
    candidate ties, e.g., for a UAV with no obstacle near or one parked on its goal), and a
    regression toward either would teach an arbitrary choice.

    Args:
        scores: ``[..., A]`` candidate scores (higher is better).
        actions: ``[A, d]`` the candidates.
        tie_tolerance: the score gap under which the two best candidates tie.

    Returns:
        ``(label [..., d], weight [...])``, the weight 1.0 or 0.0.

    Examples:
        >>> import torch
        >>> from torchrl_ctfde.objectives import teacher_labels
        >>> actions = torch.tensor([[0.5, 0.5, 0.5], [3.0, 3.0, 3.0]])
        >>> label, weight = teacher_labels(torch.tensor([[1.0, 2.0], [5.0, 5.0]]), actions)
        >>> label.tolist(), weight.tolist()
        ([[3.0, 3.0, 3.0], [0.5, 0.5, 0.5]], [1.0, 0.0])
    """
    check_number("tie_tolerance", tie_tolerance, 0)
    best = scores.argmax(-1)
    label = actions.to(scores.device)[best]
    if scores.shape[-1] < 2:
        return label, torch.zeros(scores.shape[:-1], device=scores.device)
    top2 = scores.topk(2, dim=-1).values
    weight = ((top2[..., 0] - top2[..., 1]) > tie_tolerance).to(scores.dtype)
    return label, weight


class ActionDistillationLoss(LossModule):
    """Weighted mean squared error between the actor's action and the teacher's, on the box's scale.

    With a ``value_network`` it is the Q-filtered behaviour cloning of Nair et al. (2018,
    "Overcoming Exploration in Reinforcement Learning with Demonstrations"): a labelled state is
    cloned only where the critic rates the teacher's action above the actor's,
    ``Q(z_s, a*_s) > Q(z_s, pi(z_s))``; elsewhere its weight is 0, so the critic's gradient alone
    moves the actor there. The filtered sum is still divided by the labelled states' weight, so the
    cloning term fades as the actor overtakes the teacher. The filter is evaluated without gradients.

    ``loss_distillation = sum_s w_s ||(pi(z_s) - a*_s) / (high - low)||^2 / (d sum_s w_s)``: the
    action error as a fraction of the box width per component, averaged over the labelled states
    (weight ``w_s``: :func:`teacher_labels`; states of weight 0 contribute nothing). The actor's
    output is the boxed action, so a label on the box's bound is approached without the
    pre-activation running off.

    Args:
        actor_network: the actor (reads its ``in_keys``, writes the action key).
        action_low, action_high: the action box.
        value_network: ``None`` (plain distillation) or the Q-filter's critic, reading the actor's
            inputs and the action key and writing the ``value`` key.

    Keys (``set_keys``): ``action`` (the actor's output, ``("agents", "action")``),
    ``teacher_action`` (``("agents", "teacher_action")``), ``weight``
    (``("agents", "teacher_weight")``) and ``value`` (the critic's output,
    ``("agents", "state_action_value")``). The output also holds ``labelled_fraction`` and, with a
    critic, ``q_filter_fraction`` (the share of labelled states the filter keeps).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_ctfde.modules import make_actor
        >>> from torchrl_ctfde.objectives import ActionDistillationLoss
        >>> actor = make_actor(8, num_cells=[16])
        >>> loss = ActionDistillationLoss(actor)
        >>> td = TensorDict({("agents", "observation"): torch.randn(5, 1, 8),
        ...                  ("agents", "teacher_action"): torch.full((5, 1, 3), 3.0),
        ...                  ("agents", "teacher_weight"): torch.ones(5, 1)}, [5])
        >>> out = loss(td)
        >>> out["loss_distillation"].backward()
        >>> 0.0 < out["loss_distillation"].item() < 1.0
        True
        >>> from torchrl_ctfde.modules import make_critic
        >>> filtered = ActionDistillationLoss(actor, value_network=make_critic(8, 1, centralised=False, num_cells=[16]))
        >>> 0.0 <= filtered(td)["q_filter_fraction"].item() <= 1.0
        True
    """

    @dataclass
    class _AcceptedKeys:
        action: tuple = ("agents", "action")
        teacher_action: tuple = ("agents", "teacher_action")
        weight: tuple = ("agents", "teacher_weight")
        value: tuple = ("agents", "state_action_value")

    default_keys = _AcceptedKeys

    def __init__(self, actor_network: TensorDictModuleBase, action_low: float = ACTION_LOW,
                 action_high: float = ACTION_HIGH, value_network: Optional[TensorDictModuleBase] = None):
        super().__init__()
        self.actor_network = actor_network
        self.action_low, self.action_high = float(action_low), float(action_high)
        # held by reference: the critic is trained (and saved) by the loss that owns it
        self.__dict__["value_network"] = value_network

    @torch.no_grad()
    def q_filter(self, tensordict: TensorDictBase, action: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """``[*B, n]``: whether the critic rates the teacher's action above the actor's."""
        keys, critic = self.tensor_keys, self.value_network
        inputs = tensordict.select(*(k for k in critic.in_keys if k != keys.action))

        def value(a):
            return critic(inputs.clone(False).set(keys.action, a)).get(keys.value).squeeze(-1)

        return value(target.to(action.dtype)) > value(action.detach())

    @property
    def in_keys(self):
        return [*self.actor_network.in_keys, self.tensor_keys.teacher_action, self.tensor_keys.weight]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        keys = self.tensor_keys
        out = self.actor_network(tensordict.select(*self.actor_network.in_keys).copy())
        action = out.get(keys.action)
        target = tensordict.get(keys.teacher_action)
        weight = tensordict.get(keys.weight).to(action.dtype)
        labelled = weight.sum()
        out = {"labelled_fraction": (labelled / weight.numel()).detach()}
        if self.value_network is not None:
            weight = weight * self.q_filter(tensordict, action, target).to(weight.dtype)
            out["q_filter_fraction"] = (weight.sum() / labelled.clamp(min=1.0)).detach()
        err = ((action - target) / (self.action_high - self.action_low)).pow(2).mean(-1)
        # over the labelled states, filtered or not: cloning fades as the filter keeps fewer of them
        out["loss_distillation"] = (weight * err).sum() / labelled.clamp(min=1.0)
        return TensorDict(out, [])
