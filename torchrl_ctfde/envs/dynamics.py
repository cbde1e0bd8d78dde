"""Batched point-mass UAV dynamics with gravity, drag and a position controller.

Section V of the paper evaluates the planner on a platform with "real-world gravity, drag": the
IFDS output is a *position command* fed to the UAV's position controller. ``PointMassDynamics``
integrates that loop for every UAV at once: a PD controller with gravity compensation and
velocity feed-forward tracks the command, the thrust is limited, and linear plus quadratic drag
act on the airframe (the controller does not know the drag, so it shows up as tracking error).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from torchrl_ctfde.validation import check_number, require

__all__ = ["PointMassConfig", "PointMassDynamics"]


@dataclass
class PointMassConfig:
    """Parameters of :class:`PointMassDynamics`.

    Args:
        gravity: gravitational acceleration (m/s^2), acting along ``-z``.
        drag_linear: linear drag coefficient per unit mass (1/s).
        drag_quadratic: quadratic drag coefficient per unit mass (1/m).
        kp: proportional gain of the position controller (1/s^2).
        kd: derivative gain of the position controller (1/s).
        max_acceleration: bound on the commanded (thrust) acceleration norm (m/s^2).
        substeps: integration substeps per environment step.
    """

    gravity: float = 9.81
    drag_linear: float = 0.1
    drag_quadratic: float = 0.05
    kp: float = 60.0
    kd: float = 14.0
    max_acceleration: float = 30.0
    substeps: int = 4

    def __post_init__(self):
        for name in ("gravity", "drag_linear", "drag_quadratic", "kp", "kd", "max_acceleration"):
            check_number(f"point_mass.{name}", getattr(self, name), 0)
        require(self.max_acceleration > self.gravity, "point_mass.max_acceleration",
                f"> gravity ({self.gravity}) so the UAV can hover", self.max_acceleration)
        require(int(self.substeps) >= 1, "point_mass.substeps", ">= 1", self.substeps)


class PointMassDynamics:
    """Tracks position commands with a batched point-mass model.

    Args:
        config: :class:`PointMassConfig`.
        dt: environment step (the command period).

    Examples:
        >>> import torch
        >>> from torchrl_ctfde.envs.dynamics import PointMassDynamics, PointMassConfig
        >>> dyn = PointMassDynamics(PointMassConfig(), dt=0.1)
        >>> p, v = torch.zeros(2, 3), torch.zeros(2, 3)
        >>> cmd = torch.tensor([[0.1, 0.0, 0.0], [0.0, 0.0, 0.1]])
        >>> for _ in range(20):
        ...     p, v = dyn.step(p, v, cmd, (cmd - p) / 0.1)
        >>> bool((p - cmd).norm(dim=-1).max() < 0.02)
        True
    """

    def __init__(self, config: PointMassConfig, dt: float):
        self.config = config
        self.dt = float(dt)

    def step(
        self,
        position: torch.Tensor,
        velocity: torch.Tensor,
        command: torch.Tensor,
        command_velocity: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Advances ``dt`` seconds towards ``command`` with feed-forward ``command_velocity``."""
        cfg = self.config
        n_sub = int(cfg.substeps)
        h = self.dt / n_sub
        g = torch.zeros_like(position)
        g[..., 2] = cfg.gravity
        for k in range(n_sub):
            # reference moving along the commanded segment, reaching `command` at the end of the step
            reference = command - command_velocity * (self.dt - (k + 1) * h)
            acc_cmd = cfg.kp * (reference - position) + cfg.kd * (command_velocity - velocity) + g
            norm = acc_cmd.norm(dim=-1, keepdim=True)
            acc_cmd = acc_cmd * (cfg.max_acceleration / norm.clamp(min=cfg.max_acceleration))
            speed = velocity.norm(dim=-1, keepdim=True)
            acc = acc_cmd - g - (cfg.drag_linear + cfg.drag_quadratic * speed) * velocity
            velocity = velocity + h * acc
            position = position + h * velocity
        return position, velocity
