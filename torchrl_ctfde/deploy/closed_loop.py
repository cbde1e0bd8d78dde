"""Closed-loop check in simulation: served position commands fly point-mass UAVs to their targets.

Each seeded instance is a :class:`~torchrl_ctfde.envs.PositionCommandEnv` with
``dynamics="point_mass"``: the env draws starts, goals and hazard redraws, and its point-mass
model (gravity, drag, thrust limit, position controller) flies the commands. Every step the
simulated motion capture sends the UAVs' positions (and, optionally, velocities) and the hazards
as one JSON frame to a :class:`~torchrl_ctfde.deploy.serve.GroundStation`, whose commanded
positions become the env's ``("agents", "position_command")``. Collisions are the env's count: a
new contact with a hazard (``rho_u + rho_o``) or another UAV (``2 rho_u``) is one collision.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Callable, Sequence

import torch

from torchrl_ctfde.deploy.serve import GroundStation
from torchrl_ctfde.envs.dynamics import PointMassConfig
from torchrl_ctfde.envs.position_command import PositionCommandEnv

__all__ = ["ClosedLoopResult", "run_closed_loop"]


@dataclass
class ClosedLoopResult:
    """Outcome of :func:`run_closed_loop`, per instance and in total.

    ``reached``: every UAV of the instance came within ``d_com`` of its goal;
    ``collisions``: contact events; ``steps``: frames served; ``frame_errors``: replies with
    ``ok: false``; ``success``: reached with no collision.
    """

    seeds: list = field(default_factory=list)
    reached: list = field(default_factory=list)
    collisions: list = field(default_factory=list)
    steps: list = field(default_factory=list)
    frame_errors: list = field(default_factory=list)

    @property
    def success(self) -> list:
        return [r and c == 0 for r, c in zip(self.reached, self.collisions)]

    @property
    def success_rate(self) -> float:
        return sum(self.success) / max(len(self.seeds), 1)

    def summary(self) -> dict:
        """Totals: instances, success rate, collisions, mean steps, frames with errors."""
        return {
            "instances": len(self.seeds),
            "success_rate": self.success_rate,
            "collisions": int(sum(self.collisions)),
            "mean_steps": sum(self.steps) / max(len(self.steps), 1),
            "frame_errors": int(sum(self.frame_errors)),
        }


def run_closed_loop(
    make_station: Callable[[], GroundStation],
    seeds: Sequence[int],
    *,
    n_uavs: int = 3,
    n_targets: int | None = None,
    n_hazards=(3, 5),
    change_interval: int = 15,
    max_steps: int = 200,
    point_mass: PointMassConfig | None = None,
    send_velocity: bool = False,
) -> ClosedLoopResult:
    """Flies every seeded instance with the station's commands; see the module docstring.

    Args:
        make_station: builds a fresh :class:`GroundStation` (one per instance).
        seeds: one instance per seed (the env's seed).
        n_uavs, n_targets, n_hazards, change_interval: the instances (``UAVPathfindingEnv``'s).
        max_steps: frames per instance at most; an instance stops early once every UAV arrived.
        point_mass: the plant's :class:`PointMassConfig` (default: the env's default).
        send_velocity: frames carry the true velocities; otherwise the station estimates them
            from successive positions, as from motion capture alone.

    Returns:
        :class:`ClosedLoopResult`.

    Examples:
        >>> from torchrl_ctfde.deploy import SwarmRuntime, make_checkpoint
        >>> from torchrl_ctfde.deploy.closed_loop import run_closed_loop
        >>> from torchrl_ctfde.deploy.serve import GroundStation
        >>> from torchrl_ctfde.modules.actor_critic import make_actor
        >>> ckpt = make_checkpoint(make_actor(32, num_cells=[16]), observation_dim=32, num_cells=[16],
        ...                        mean_field=None, scenario={})
        >>> rt = SwarmRuntime.from_checkpoint(ckpt)
        >>> res = run_closed_loop(lambda: GroundStation(rt), seeds=[0], n_uavs=2, n_hazards=1, max_steps=20)
        >>> res.summary()["instances"], res.steps, res.collisions
        (1, [20], [0])
    """
    result = ClosedLoopResult()
    n_targets = n_uavs if n_targets is None else n_targets
    for seed in seeds:
        station = make_station()
        cfg = station.runtime.scenario
        # the env flies the served commands: its point-mass plant, contact counting, arrival
        # latch and seeded hazard redraws are the ones training and evaluation use
        env = PositionCommandEnv(
            num_envs=1, n_uavs=n_uavs, n_targets=n_targets, n_hazards=n_hazards, change_interval=change_interval,
            dynamics="point_mass", point_mass=point_mass, max_steps=max_steps, scenario=cfg, seed=int(seed),
            max_speed=cfg.u_max,
        )
        td = env.reset()
        ids = [f"uav{i}" for i in range(n_uavs)]
        targets = {i: g for i, g in zip(ids, td["agents", "goal"][0].tolist())}
        errors = steps = 0
        for k in range(max_steps):
            pos, vel = td["agents", "position"][0], td["agents", "velocity"][0]
            uavs = dict(zip(ids, pos.tolist()))
            if send_velocity:
                uavs = {i: {"position": p, "velocity": v} for i, p, v in zip(ids, pos.tolist(), vel.tolist())}
            hazards = td["hazards", "position"][0][td["hazards", "mask"][0, :, 0]].tolist()
            frame = {"frame": k, "t": round(k * cfg.dt, 9), "uavs": uavs,
                     "hazards": [{"position": h, "radius": cfg.rho_o} for h in hazards]}
            if k == 0:
                frame["targets"] = targets
            reply = station.handle_line(json.dumps(frame))
            errors += not reply["ok"]
            commands = reply["commands"]
            # a UAV the station never commanded (never seen) is left holding where it is
            cmd = torch.tensor([commands[i]["position"] if i in commands else pos[r].tolist()
                                for r, i in enumerate(ids)])
            td = env.step(td.set(("agents", "position_command"), cmd.unsqueeze(0)))["next"]
            steps += 1
            if bool(td["done"].all()):
                break
        result.seeds.append(int(seed))
        result.reached.append(bool(td["agents", "info", "reached"].all()))
        result.collisions.append(int(td["agents", "info", "collisions"].sum()))
        result.steps.append(steps)
        result.frame_errors.append(errors)
    return result
