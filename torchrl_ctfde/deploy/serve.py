r"""Ground-station loop: motion-capture frames in, per-UAV position commands out, one JSON line each.

Run::

    python -m torchrl_ctfde.deploy.serve --policy policy.pt2 < frames.jsonl > commands.jsonl

``--decision FILE`` (from :func:`~torchrl_ctfde.deploy.compile_decision`, compiled once on the
ground station) or ``--compile`` (``torch.compile`` at start-up) make each decision several
times faster than the eager default.

Every input line is one motion-capture frame; every frame gets exactly one output line, written
and flushed before the next frame is read. Blank lines are skipped.

Frame (input)::

    {"frame": 17,                                   # optional, echoed back
     "t": 1.7,                                      # optional, seconds (mocap timestamp)
     "uavs": {"cf1": [x, y, z],                     # id -> position, or
              "cf2": {"position": [x, y, z], "velocity": [vx, vy, vz]}},   # with a velocity
     "hazards": [{"position": [x, y, z], "radius": 0.5}, ...],   # the current hazard set
     "targets": {"cf1": [x, y, z], "cf2": [x, y, z]},            # goals; persist once given
     "starts": {"cf1": [x, y, z]}}                               # optional, default: first fix

* The roster is every id that has been given a target. ``hazards`` replaces the previous set
  (``[]``: none); a frame without the key keeps the previous set.
* Velocities: a UAV's ``velocity`` when given (e.g. the mocap rigid-body or the Crazyflie's
  state estimate), otherwise the finite difference of its last two fixes over their ``t``
  (``dt`` of the trained scenario per frame when frames carry no ``t``).

Reply (output)::

    {"frame": 17, "t": 1.7, "ok": true,
     "commands": {"cf1": {"position": [x, y, z], "velocity": [vx, vy, vz], "yaw": 0.0,
                          "mode": "plan" | "arrived" | "hold"}},
     "errors": []}

``mode`` is ``"plan"`` for a planned step, ``"arrived"`` for a UAV parked on its goal (it
holds its position, as in training), ``"hold"`` when the UAV could not be planned this frame.
Faults never stop the loop; each is reported in ``errors`` (naming the field) and ``ok`` is
false:

* a roster UAV missing from the frame, or with a NaN, infinite, malformed or out-of-bounds
  position (outside the scenario's world box by more than ``--margin``): it is commanded to
  hold its last good position, and that position stays an obstacle for the others;
* an id without a target: reported, not commanded, kept as an obstacle when its fix is valid;
* malformed hazards or targets, a line that is not JSON or not an object: every known UAV is
  commanded to hold its last good position.

Mapping to a Crazyflie stack (cflib), as in section V-E of the paper (Optitrack positions in,
position commands out):

* **Frame and units**: the scenario's world frame, right-handed, z up, metres, m/s, the same
  frame the policy was trained in (world box ``ScenarioConfig.world_low/high``). Configure the
  motion-capture system to stream z-up (Motive's default is y-up) with its origin where the
  scenario's is, and scale or shrink the scenario to the flight arena before training. Send the
  same fixes to each Crazyflie's estimator (``cf.extpos.send_extpos(x, y, z)`` or
  ``send_extpose``) so that its onboard position controller tracks in this frame.
* **Setpoints**: ``commands[id]["position"]`` is the position the UAV should reach one scenario
  step ``dt`` later (``p + ubar dt``, 0.1 s by default); stream it with
  ``cf.commander.send_position_setpoint(x, y, z, yaw)`` (yaw in degrees, ``0``: the policy does
  not plan yaw), or with ``send_full_state_setpoint`` giving ``velocity`` (``ubar``) as the
  velocity feed-forward, like the trained point-mass controller. Alternatively the high-level
  commander, ``cf.high_level_commander.go_to(x, y, z, 0.0, dt)``.
* **Rate**: plan at ``1 / dt`` (10 Hz by default: mocap frames decimated to that rate, since a
  command is one ``dt`` step of the plan) and re-send the latest setpoint at a higher rate (e.g.
  50-100 Hz) in between; the firmware's commander watchdog levels and then stops a Crazyflie
  whose streamed setpoints stop (about 0.5 s and 2 s), so a ground station that loses this
  process must land the UAVs itself. Take off to the start positions with the high-level
  commander before streaming, and land after every UAV reports ``"arrived"``.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from typing import Any, Iterable, TextIO

import torch

from torchrl_ctfde.deploy.runtime import SwarmRuntime

__all__ = ["GroundStation", "main"]


class FrameError(ValueError):
    """A problem with one field of a frame."""


_NUMBER = (int, float)


def _vec3(value: Any, field: str) -> list[float]:
    # exact type checks: JSON gives lists, ints and floats; bools and strings are rejected
    if type(value) is not list or len(value) != 3:
        kind = "an object" if isinstance(value, dict) else json.dumps(value)[:60]
        raise FrameError(f"{field} must be a list [x, y, z], got {kind}")
    x, y, z = value
    if type(x) not in _NUMBER or type(y) not in _NUMBER or type(z) not in _NUMBER:
        raise FrameError(f"{field} must hold 3 numbers, got {json.dumps(value)[:60]}")
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
        raise FrameError(f"{field} is not finite: {value}")
    return [float(x), float(y), float(z)]


def _micrometres(x: torch.Tensor) -> list:
    # float32 printed in full is mostly noise digits: round to 1e-6 m (in double, then listed)
    return (torch.round(x.double() * 1e6) / 1e6).tolist()


def _nan_safe_json(obj) -> str:
    return json.dumps(obj, allow_nan=False, separators=(",", ":"))


class GroundStation:
    """Turns motion-capture frames into per-UAV position commands (the state of the serve loop).

    Args:
        runtime: the :class:`~torchrl_ctfde.deploy.SwarmRuntime` that decides.
        margin: how far (metres) outside the world box a fix may be before it is out of bounds.
        frame_dt: seconds between frames without ``t`` (default: the scenario's ``dt``).

    Examples:
        >>> import torch
        >>> from torchrl_ctfde.deploy import SwarmRuntime, make_checkpoint
        >>> from torchrl_ctfde.deploy.serve import GroundStation
        >>> from torchrl_ctfde.modules.actor_critic import make_actor
        >>> ckpt = make_checkpoint(make_actor(32, num_cells=[16]), observation_dim=32, num_cells=[16],
        ...                        mean_field=None, scenario={})
        >>> station = GroundStation(SwarmRuntime.from_checkpoint(ckpt))
        >>> reply = station.handle_frame({"frame": 0, "uavs": {"cf1": [-4.0, 0.0, 2.0]},
        ...                               "hazards": [], "targets": {"cf1": [4.0, 0.0, 2.0]}})
        >>> reply["ok"], reply["commands"]["cf1"]["position"], reply["commands"]["cf1"]["mode"]
        (True, [-3.9, 0.0, 2.0], 'plan')
        >>> station.handle_line("{not json")["errors"][0][:14]
        'malformed JSON'
        >>> station.handle_frame({"frame": 2, "uavs": {}})["commands"]["cf1"]["mode"]  # cf1 lost
        'hold'
    """

    def __init__(self, runtime: SwarmRuntime, *, margin: float = 0.5, frame_dt: float | None = None):
        self.runtime = runtime
        cfg = runtime.scenario
        self.low = [lo - margin for lo in cfg.world_low]
        self.high = [hi + margin for hi in cfg.world_high]
        self.frame_dt = cfg.dt if frame_dt is None else float(frame_dt)
        self.targets: dict[str, list[float]] = {}
        self.starts: dict[str, list[float]] = {}
        self.last_fix: dict[str, tuple[list[float], float]] = {}  # id -> (position, time)
        self.arrived: dict[str, bool] = {}
        self.hazards: list[tuple[list[float], float]] = []
        self.frames = 0
        self._clock = 0.0

    # ------------------------------------------------------------------ parsing
    def _parse_hazards(self, value) -> list[tuple[list[float], float]]:
        if not isinstance(value, list):
            raise FrameError(f"hazards must be a list of {{'position', 'radius'}}, got {type(value).__name__}")
        out = []
        for k, h in enumerate(value):
            if not isinstance(h, dict) or "position" not in h:
                raise FrameError(f"hazards[{k}] must be an object with 'position' and 'radius'")
            pos = _vec3(h["position"], f"hazards[{k}].position")
            r = h.get("radius", self.runtime.scenario.rho_o)
            if isinstance(r, bool) or not isinstance(r, (int, float)) or not math.isfinite(r) or r <= 0:
                raise FrameError(f"hazards[{k}].radius must be a positive number, got {json.dumps(r)}")
            out.append((pos, float(r)))
        return out

    def _parse_points(self, value, field: str) -> dict[str, list[float]]:
        if not isinstance(value, dict):
            raise FrameError(f"{field} must be an object id -> [x, y, z], got {type(value).__name__}")
        return {str(i): _vec3(p, f"{field}.{i}") for i, p in value.items()}

    def _in_bounds(self, p: list[float]) -> bool:
        return all(lo <= x <= hi for x, lo, hi in zip(p, self.low, self.high))

    # ------------------------------------------------------------------ frames
    def _hold_all(self, frame_id, t, errors: list[str]) -> dict:
        commands = {
            i: {"position": fix[0], "velocity": [0.0, 0.0, 0.0], "yaw": 0.0, "mode": "hold"}
            for i, fix in self.last_fix.items()
            if i in self.targets
        }
        return {"frame": frame_id, "t": t, "ok": False, "commands": commands, "errors": errors}

    def handle_line(self, line: str) -> dict:
        """Answers one input line (see the module docstring); never raises on bad input."""
        try:
            frame = json.loads(line)
        except ValueError as err:
            self.frames += 1
            return self._hold_all(None, None, [f"malformed JSON: {err}"])
        return self.handle_frame(frame)

    def handle_frame(self, frame) -> dict:
        """Answers one decoded frame (see the module docstring); never raises on bad input."""
        self.frames += 1
        if not isinstance(frame, dict):
            return self._hold_all(None, None, [f"frame must be a JSON object, got {type(frame).__name__}"])
        frame_id = frame.get("frame")
        t = frame.get("t")
        errors: list[str] = []
        if t is not None and (isinstance(t, bool) or not isinstance(t, (int, float)) or not math.isfinite(t)):
            errors.append(f"t must be a finite number, got {json.dumps(t)}; using the frame clock")
            t = None
        now = self._clock + self.frame_dt if t is None else float(t)
        self._clock = now
        try:
            hazards = self._parse_hazards(frame["hazards"]) if "hazards" in frame else self.hazards
            targets = self._parse_points(frame["targets"], "targets") if "targets" in frame else {}
            starts = self._parse_points(frame["starts"], "starts") if "starts" in frame else {}
            uavs = frame.get("uavs", {})
            if not isinstance(uavs, dict):
                raise FrameError(f"uavs must be an object id -> position, got {type(uavs).__name__}")
        except FrameError as err:
            return self._hold_all(frame_id, t, errors + [f"{err}; holding every UAV"])
        self.hazards = hazards
        for i, goal in targets.items():
            if self.targets.get(i) != goal:
                self.arrived[i] = False
            self.targets[i] = goal
        self.starts.update(starts)

        fixes: dict[str, tuple[list[float], list[float] | None]] = {}
        for raw_id, value in uavs.items():
            i = str(raw_id)
            try:
                if isinstance(value, dict):
                    if "position" not in value:
                        raise FrameError(f"uavs.{i} has no 'position'")
                    pos = _vec3(value["position"], f"uavs.{i}.position")
                    vel = _vec3(value["velocity"], f"uavs.{i}.velocity") if value.get("velocity") is not None else None
                else:
                    pos, vel = _vec3(value, f"uavs.{i}"), None
                if not self._in_bounds(pos):
                    raise FrameError(f"uavs.{i} position {pos} is out of bounds [{self.low}, {self.high}]")
            except FrameError as err:
                errors.append(f"{err}; holding" if i in self.targets else str(err))
                continue
            fixes[i] = (pos, vel)

        # rows: planned UAVs, then held roster UAVs and foreign UAVs (obstacles only)
        planned, held, foreign = [], [], []
        for i in self.targets:
            if i in fixes:
                planned.append(i)
            elif i in self.last_fix:
                held.append(i)
                if i not in uavs:
                    errors.append(f"uavs.{i} missing from frame; holding its last position")
            elif i not in uavs:
                errors.append(f"uavs.{i} missing from frame and never seen; no command")
        for i in fixes:
            if i not in self.targets:
                foreign.append(i)
                errors.append(f"uavs.{i} is an unknown id (no target); not commanded, treated as an obstacle")

        d_com = self.runtime.scenario.d_com
        for i in planned:  # latched, as in the env: a UAV parks on the frame it is first seen inside
            if math.dist(fixes[i][0], self.targets[i]) < d_com:
                self.arrived[i] = True
        rows = planned + held + foreign
        pos_rows, vel_rows, start_rows, goal_rows, parked_rows = [], [], [], [], []
        for i in rows:
            if i in fixes:
                p, v = fixes[i]
                if v is None:
                    v = [0.0, 0.0, 0.0]
                    if i in self.last_fix and now > self.last_fix[i][1]:
                        q, tq = self.last_fix[i]
                        v = [(a - b) / (now - tq) for a, b in zip(p, q)]
            else:
                p, v = self.last_fix[i][0], [0.0, 0.0, 0.0]
            pos_rows.append(p)
            vel_rows.append(v)
            start_rows.append(self.starts.setdefault(i, p) if i in self.targets else p)
            goal_rows.append(self.targets.get(i, p))
            parked_rows.append(i not in planned or self.arrived.get(i, False))
        commands = {}
        if rows:
            try:
                decision = self._decide(pos_rows, vel_rows, start_rows, goal_rows, parked_rows, hazards)
            except ValueError as err:
                return self._hold_all(frame_id, t, errors + [f"planning failed: {err}; holding every UAV"])
            cmd, ubar = _micrometres(decision.command), _micrometres(decision.velocity)
            for r, i in enumerate(planned):
                mode = "arrived" if parked_rows[r] else "plan"
                commands[i] = {"position": cmd[r], "velocity": ubar[r], "yaw": 0.0, "mode": mode}
            for r, i in enumerate(held, start=len(planned)):
                commands[i] = {"position": pos_rows[r], "velocity": [0.0, 0.0, 0.0], "yaw": 0.0, "mode": "hold"}
        for i, (p, _) in fixes.items():
            self.last_fix[i] = (p, now)
        return {"frame": frame_id, "t": t, "ok": not errors, "commands": commands, "errors": errors}

    def _decide(self, pos, vel, start, goal, parked, hazards):
        rt = self.runtime
        if hazards:
            hz = torch.tensor([h[0] for h in hazards])
            radius = torch.tensor([float(h[1]) for h in hazards], dtype=torch.float64)
        else:
            hz, radius = torch.zeros(0, 3), None
        return rt.act(
            torch.tensor(pos), torch.tensor(vel), torch.tensor(start), torch.tensor(goal), hz,
            hazard_radius=radius, parked=torch.tensor(parked), validate=False,
        )

    def serve(self, lines: Iterable[str], out: TextIO) -> int:
        """Answers every non-blank line of ``lines`` on ``out`` (flushed per frame); returns the count."""
        count = 0
        for line in lines:
            if not line.strip():
                continue
            try:
                reply = self.handle_line(line)
            except Exception as err:  # a bug must not take the swarm's ground station down
                reply = self._hold_all(None, None, [f"internal error: {type(err).__name__}: {err}"])
            out.write(_nan_safe_json(reply) + "\n")
            out.flush()
            count += 1
        return count


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point (``python -m torchrl_ctfde.deploy.serve --help``)."""
    parser = argparse.ArgumentParser(
        prog="python -m torchrl_ctfde.deploy.serve",
        description="Read motion-capture frames (JSON lines) on stdin, write per-UAV position commands on stdout.",
    )
    parser.add_argument("--policy", required=True, help="policy file written by torchrl_ctfde.deploy.export_policy")
    parser.add_argument("--margin", type=float, default=0.5,
                        help="metres outside the world box before a fix is out of bounds")
    parser.add_argument("--frame-dt", type=float, default=None,
                        help="seconds between frames without 't' (default: scenario dt)")
    parser.add_argument("--central", action="store_true",
                        help="every UAV is an obstacle of every other (CTPDE planner)")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--compile", action="store_true",
                        help="torch.compile the decision (several times faster; compiled at start-up, tens of seconds)")
    parser.add_argument("--decision", default=None,
                        help="the policy's decision compiled ahead of time (torchrl_ctfde.deploy.compile_decision)")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    runtime = SwarmRuntime.load(args.policy, local=False if args.central else None, compile=args.compile,
                                decision=args.decision)
    if args.compile:
        seconds = runtime.warmup()
        print(f"serve: decision compiled in {seconds:.1f} s", file=sys.stderr, flush=True)
    station = GroundStation(runtime, margin=args.margin, frame_dt=args.frame_dt)
    station.serve(sys.stdin, sys.stdout)
    return 0


if __name__ == "__main__":
    sys.exit(main())
