"""The pathfinding env driven by position commands instead of IFDS parameters.

RRT*, ACO and ORCA output where each UAV should go, not ``(psi, theta, phi)``.
:class:`PositionCommandEnv` is :class:`~torchrl_ctfde.envs.UAVPathfindingEnv` with the IFDS step
replaced by "fly toward the commanded position, at most ``max_speed * dt`` per step"; everything
else (instances, hazard redraws from the same seeded generator, reward ``r_path``, contacts,
done flags, keys) is the parent's, so planners and policies are scored by the same rules on the
same seeded instances.

The subclass only swaps the action spec and hands the command to the parent's
:func:`~torchrl_ctfde.envs.uav_env.transition` (its ``position_command`` input), so every other
rule of the step is the parent's code.
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import Unbounded

from torchrl_ctfde.envs.uav_env import UAVPathfindingEnv
from torchrl_ctfde.validation import check_number, require

__all__ = ["PositionCommandEnv"]


class PositionCommandEnv(UAVPathfindingEnv):
    """:class:`~torchrl_ctfde.envs.UAVPathfindingEnv` whose action is a position command per UAV.

    The action ``("agents", "position_command")`` (``[num_envs, n_uavs, 3]``) is where each UAV
    should be after the step; the UAV moves toward it by at most ``max_speed * dt`` (kinematic), or
    the point-mass controller tracks the clipped command. Parked UAVs (arrived) hold position.

    Args:
        *args: as :class:`~torchrl_ctfde.envs.UAVPathfindingEnv`.
        max_speed: speed bound of the commanded motion (default ``scenario.v0``, the speed of the
            IFDS initial flow).
        **kwargs: as :class:`~torchrl_ctfde.envs.UAVPathfindingEnv` (``planner_dropout`` must be 0:
            it has no meaning without a centralised IFDS planner).

    Examples:
        >>> import torch
        >>> from torchrl.envs.utils import check_env_specs
        >>> from torchrl_ctfde.envs import PositionCommandEnv
        >>> env = PositionCommandEnv(num_envs=2, n_uavs=3, n_targets=2, seed=0)
        >>> check_env_specs(env)
        >>> td = env.reset()
        >>> td["agents", "position_command"] = td["agents", "goal"]  # straight at the goal
        >>> out = env.step(td)
        >>> step = (out["next", "agents", "position"] - td["agents", "position"]).norm(dim=-1)
        >>> bool((step <= 0.1 + 1e-6).all())
        True
    """

    def __init__(self, *args, max_speed: float | None = None, **kwargs):
        dropout = kwargs.get("planner_dropout", 0.0)
        require(not dropout, "planner_dropout", "0 for PositionCommandEnv", dropout)
        super().__init__(*args, **kwargs)
        self.max_speed = check_number("max_speed", self.scenario.v0 if max_speed is None else max_speed, 0,
                                      low_open=True)

    def _make_specs(self) -> None:
        super()._make_specs()
        self.action_spec = self._agents_spec(
            position_command=Unbounded(shape=(self.num_envs, self.n_uavs, 3), dtype=torch.float32, device=self.device)
        )

    def _step_inputs(self, tensordict: TensorDictBase):
        cmd = tensordict.get(("agents", "position_command"))
        expected = (self.num_envs, self.n_uavs, 3)
        if tuple(cmd.shape) != expected:
            raise ValueError(f"('agents', 'position_command') must have shape {expected}, got {tuple(cmd.shape)}.")
        if self.validate_actions and not bool(torch.isfinite(cmd).all()):
            raise ValueError("('agents', 'position_command') must be finite.")
        return None, {"position_command": cmd.to(self._pos), "max_speed": self.max_speed}
