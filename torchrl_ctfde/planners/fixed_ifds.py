"""IFDS with fixed parameters: the untrained planner every learned policy is compared against."""
from __future__ import annotations

from typing import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_ctfde.envs.uav_env import ACTION_HIGH, ACTION_LOW
from torchrl_ctfde.validation import require

__all__ = ["FixedIFDSPolicy"]


class FixedIFDSPolicy(TensorDictModuleBase):
    """Writes the same IFDS parameters ``(psi, theta, phi)`` for every UAV at every step.

    With the default, the mid-point of the action box, this is what an untrained actor whose
    output is centred in the box plans: the baseline a learned policy must beat.

    Args:
        action: ``(psi, theta, phi)``, each inside ``[0.1, 3.0]``. Default: the box mid-point.
        action_key: where to write the action.
        observation_key: an entry whose leading dims ``[*B, n_agents]`` give the action's shape.

    Examples:
        >>> from torchrl_ctfde.envs import UAVPathfindingEnv
        >>> from torchrl_ctfde.planners import FixedIFDSPolicy
        >>> env = UAVPathfindingEnv(num_envs=2, seed=0)
        >>> td = env.rollout(5, FixedIFDSPolicy())
        >>> td["agents", "action"][0, 0, 0].tolist()
        [1.5499999523162842, 1.5499999523162842, 1.5499999523162842]
    """

    def __init__(
        self,
        action: Sequence[float] | None = None,
        action_key=("agents", "action"),
        observation_key=("agents", "observation"),
    ):
        super().__init__()
        mid = 0.5 * (ACTION_LOW + ACTION_HIGH)
        action = [mid] * 3 if action is None else [float(a) for a in action]
        require(len(action) == 3 and all(ACTION_LOW <= a <= ACTION_HIGH for a in action), "action",
                f"three values (psi, theta, phi) in [{ACTION_LOW}, {ACTION_HIGH}]", action)
        self.register_buffer("action", torch.tensor(action, dtype=torch.float32))
        self.action_key, self.observation_key = action_key, observation_key
        self.in_keys, self.out_keys = [observation_key], [action_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get(self.observation_key)
        action = self.action.to(obs.device).expand(*obs.shape[:-1], 3).clone()
        return tensordict.set(self.action_key, action)
