"""Distilling a planner into an actor: a weighted regression of the actor's action on the teacher's.

:class:`ActionDistillationLoss` is the loss of the planner-guided learner
(:mod:`torchrl_ctfde.training.lookahead_distillation`); :func:`teacher_labels` turns the
lookahead's candidate scores into labels and weights.
"""
from __future__ import annotations

from dataclasses import dataclass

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

    ``loss_distillation = sum_s w_s ||(pi(z_s) - a*_s) / (high - low)||^2 / (d sum_s w_s)``: the
    action error as a fraction of the box width per component, averaged over the labelled states
    (weight ``w_s``: :func:`teacher_labels`; states of weight 0 contribute nothing). The actor's
    output is the boxed action, so a label on the box's bound is approached without the
    pre-activation running off.

    Args:
        actor_network: the actor (reads its ``in_keys``, writes the action key).
        action_low, action_high: the action box.

    Keys (``set_keys``): ``action`` (the actor's output, ``("agents", "action")``),
    ``teacher_action`` (``("agents", "teacher_action")``) and ``weight``
    (``("agents", "teacher_weight")``).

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
    """

    @dataclass
    class _AcceptedKeys:
        action: tuple = ("agents", "action")
        teacher_action: tuple = ("agents", "teacher_action")
        weight: tuple = ("agents", "teacher_weight")

    default_keys = _AcceptedKeys

    def __init__(self, actor_network: TensorDictModuleBase, action_low: float = ACTION_LOW,
                 action_high: float = ACTION_HIGH):
        super().__init__()
        self.actor_network = actor_network
        self.action_low, self.action_high = float(action_low), float(action_high)

    @property
    def in_keys(self):
        return [*self.actor_network.in_keys, self.tensor_keys.teacher_action, self.tensor_keys.weight]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        keys = self.tensor_keys
        out = self.actor_network(tensordict.select(*self.actor_network.in_keys).copy())
        action = out.get(keys.action)
        target = tensordict.get(keys.teacher_action)
        weight = tensordict.get(keys.weight).to(action.dtype)
        err = ((action - target) / (self.action_high - self.action_low)).pow(2).mean(-1)
        labelled = weight.sum()
        loss = (weight * err).sum() / labelled.clamp(min=1.0)
        return TensorDict({"loss_distillation": loss, "labelled_fraction": (labelled / weight.numel()).detach()}, [])
