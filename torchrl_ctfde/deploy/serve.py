r"""Ground-station loop: motion-capture frames in, per-UAV position commands out, one JSON line each.

Run::

    python -m torchrl_ctfde.deploy.serve --policy policy.pt2 < frames.jsonl > commands.jsonl

or, flying the lookahead planner (:meth:`~torchrl_ctfde.deploy.SwarmRuntime.lookahead`, in the
default scenario) instead of an actor file::

    python -m torchrl_ctfde.deploy.serve --planner lookahead [--horizon 10] [--gamma 1.0] \
        [--actions "psi,theta,phi;psi,theta,phi;..."] [--safety-margin 0.1 [--safety-rate 0.5] \
        [--refine-grid 5]] < frames.jsonl > commands.jsonl

``--safety-margin`` turns on the lookahead's separation barrier (for dense swarms) and
``--refine-grid`` the finer grid searched where the barrier finds no safe candidate
(:class:`~torchrl_ctfde.planners.LookaheadIFDSPolicy`).

``--decision FILE`` (from :func:`~torchrl_ctfde.deploy.compile_decision`, compiled once on the
ground station) or ``--compile`` (``torch.compile`` at start-up) make each decision several
times faster than the eager default. With ``--planner lookahead``, ``--compile --uavs N``
compiles the lookahead's rollouts for a swarm of ``N`` planned UAVs (the roster and the unknown
ids flown around) at start-up; a frame with another count compiles again (minutes the first time).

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
* A policy of the neighbour-set layout (``neighbours = k``) also reads each UAV's ``k`` nearest
  UAVs within ``d_nei`` (from the fixes and velocities above; every UAV of the frame counts,
  held and unknown ones included) and its path-length share. The station counts each UAV's path
  from its fixes: the length of the polyline of its successive valid fixes, from ``0`` at its
  first fix and again whenever a frame gives it a new target (a new leg, as the arrival latch).
  The lookahead reads these path lengths too, and the arrival latches as its parked UAVs.

Reply (output)::

    {"frame": 17, "t": 1.7, "ok": true,
     "commands": {"cf1": {"position": [x, y, z], "velocity": [vx, vy, vz], "yaw": 0.0,
                          "mode": "plan" | "arrived" | "hold"}},
     "errors": []}

``mode`` is ``"plan"`` for a planned step, ``"arrived"`` for a UAV parked on its goal (it
holds its position, as in training), ``"hold"`` when the UAV could not be planned this frame.

What is accepted. The *arena* is the scenario's world box (``ScenarioConfig.world_low/high``);
the *validation box* is the arena grown by ``--margin`` (0.5 m by default) on every side, to
tolerate motion-capture noise at the walls. Every number is checked in the precision it is
planned in (float32) before planning, so nothing that reaches the planner is NaN, infinite or
beyond float32's range (about 3.4e38, which also covers integers of hundreds of digits):

* positions (fixes), ``targets``, ``starts`` and hazard positions: 3 numbers inside the
  validation box;
* velocities (given, or estimated from the last two fixes): 3 numbers, speed at most
  ``--max-speed`` (default ``4 * u_max``, 20 m/s for the default scenario);
* hazard ``radius``: a number from 0.001 m up to the largest the trained scenario admits
  (default: the trained ``rho_o``);
* ``frame``: ``null``, a number within ``+-2**53`` or a string of at most 64 characters;
  ``t``: ``null`` or a number within ``+-1e10`` s. Both are validated before they are echoed
  (an invalid one is echoed as ``null``);
* no key may appear twice in one object (frames are parsed with an ``object_pairs_hook`` that
  keeps duplicates visible).

Every reply is written with ``allow_nan=False``: it holds finite numbers only.

Faults never stop the loop; each is reported in ``errors`` (naming the field, the UAV or the
hazard, and the allowed range) and ``ok`` is false:

* **per UAV**: a roster UAV missing from the frame, listed twice in ``uavs``, or with a
  malformed, non-finite, float32-overflowing or out-of-bounds position or velocity: it is
  commanded to hold its last good position, and that position stays an obstacle for the others;
  the other UAVs are planned as usual. An id without a target is reported, not commanded, and
  kept as an obstacle when its fix is valid. A velocity *estimated* from two fixes that is faster
  than ``--max-speed`` (a jump of the fix, or fixes a moment apart) is reported and scaled down to
  ``--max-speed``; the UAV is planned;
* **per frame** (the frame is refused): a line that is not UTF-8, not JSON or not an object; a
  key given twice at the top level; an invalid ``frame`` or ``t``; malformed, duplicated or
  out-of-bounds ``targets``, ``starts`` or ``hazards``; a planning failure. Every known UAV is
  commanded to hold its last good position and the station's state (roster, targets, starts,
  fixes, hazards, clock) is left exactly as it was before the frame;
* **anything unexpected** (a bug): :meth:`GroundStation.serve` wraps each line, from parsing to
  writing the reply, in one error boundary. The exception becomes a refused frame whose error
  is ``internal error: <type>: <message>``, the state is restored to what it was before the
  line, one line is logged to stderr, and the loop goes on. Only a failure to write to stdout
  (the reader has gone, so no reply can reach it) ends the loop, with exit status 1.

No command leaves the arena: as a last guard after planning, a command with a non-finite
coordinate is replaced by a hold (reported), and every command (planned, arrived or hold) is
clamped into the arena box; when a planned command is clamped, its ``velocity`` becomes the
clamped step over ``dt``. A target inside the margin is therefore approached up to the wall (it
counts as reached within ``d_com``), and a UAV whose fix lies in the margin is commanded back in.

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
import os
import sys
from collections.abc import Iterable
from typing import Any, TextIO

import numpy as np
import torch

from torchrl_ctfde.deploy.runtime import SwarmRuntime
from torchrl_ctfde.envs.scenario import ScenarioConfig
from torchrl_ctfde.envs.uav_env import ACTION_HIGH, ACTION_LOW
from torchrl_ctfde.planners.tuned_ifds import action_grid

__all__ = ["GroundStation", "main"]

F32_MAX = float(torch.finfo(torch.float32).max)  # 3.4028234663852886e38
FRAME_ID_MAX = 2 ** 53  # integers beyond this are not exact in a double (JSON readers in JavaScript)
FRAME_ID_CHARS = 64
T_MAX = 1e10  # seconds: UNIX time fits, with about 2e-6 s of double resolution
MIN_RADIUS = 1e-3  # metres: a smaller hazard radius underflows the planner's float32 arithmetic
_NUMBER = (int, float)  # exact types: JSON gives ints and floats; bools are not numbers here
_AXES = "xyz"


class FrameError(ValueError):
    """A problem with one field of a frame (the message names the field)."""


class _Refused(Exception):
    """The whole frame is refused: every UAV holds, the state is unchanged."""

    def __init__(self, errors: list[str]):
        super().__init__("; ".join(errors))
        self.errors = errors


class _Object(dict):
    """A decoded JSON object that remembers the keys it was given more than once."""

    duplicates: tuple = ()


def _object_pairs(pairs: list) -> _Object:
    # json's object_pairs_hook: a plain dict, plus the repeated keys when there are any
    obj = _Object(pairs)
    if len(obj) != len(pairs):
        seen: set = set()
        obj.duplicates = tuple(dict.fromkeys(k for k, _ in pairs if k in seen or seen.add(k)))
    return obj


# built once: json.loads / json.dumps with options build a new decoder / encoder on every call
_DECODER = json.JSONDecoder(object_pairs_hook=_object_pairs)
_ENCODER = json.JSONEncoder(allow_nan=False, separators=(",", ":"))


def _decode(line: str):
    return _DECODER.decode(line)


def _dumps(obj) -> str:
    return _ENCODER.encode(obj)


def _brief(value: Any) -> str:
    """A short description of a JSON value for an error message (never recursive, never huge)."""
    if value is None:
        return "null"
    if value is True or value is False:
        return "true" if value else "false"
    if type(value) is int:
        if -10 ** 15 < value < 10 ** 15:
            return str(value)
        try:
            return f"an integer of {len(str(abs(value)))} digits"
        except ValueError:  # beyond the interpreter's limit on converting integers to text
            return f"an integer of about {int((value.bit_length() - 1) * 0.30103) + 1} digits"
    if type(value) is float:
        if math.isnan(value):
            return "NaN"
        if math.isinf(value):
            return "Infinity" if value > 0 else "-Infinity"
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value[:40]) + ("..." if len(value) > 40 else "")
    if isinstance(value, list):
        return f"a list of {len(value)} items"
    if isinstance(value, dict):
        return f"an object with {len(value)} keys"
    return f"a {type(value).__name__}"


def _duplicates(obj: dict, what: str) -> None:
    dup = getattr(obj, "duplicates", ())
    if dup:
        keys = ", ".join(_brief(k) for k in dup[:5]) + (", ..." if len(dup) > 5 else "")
        raise FrameError(f"{what} has the key{'s' if len(dup) > 1 else ''} {keys} more than once")


def _bad_number(field: str, value: Any, allowed: str, f32: bool = True) -> str:
    """Why ``value`` is not a number in ``allowed`` (for a value that failed the range test);
    ``f32``: the value is planned in float32 (say so when it overflows it)."""
    if type(value) not in _NUMBER:
        return f"{field} must be a number, got {_brief(value)}"
    if type(value) is float and not math.isfinite(value):
        return f"{field} is {_brief(value)}, not a finite number (allowed: {allowed})"
    if f32 and abs(value) > F32_MAX:
        return (f"{field} = {_brief(value)} is not finite in float32, the planner's precision "
                f"(|x| <= {F32_MAX:.8g}; allowed: {allowed})")
    return f"{field} = {_brief(value)} is out of range (allowed: {allowed})"


class _Box:
    """Per-axis bounds of 3-vectors and how to name them in an error."""

    def __init__(self, low, high, name: str, unit: str = ""):
        self.low, self.high = [float(x) for x in low], [float(x) for x in high]
        self.allowed = [f"{name} {_AXES[a]} range [{self.low[a]:g}, {self.high[a]:g}]{unit}" for a in range(3)]

    def vec3(self, value: Any, field: str, label: str | None = None) -> list[float]:
        """``value`` as 3 floats inside the box; raises :class:`FrameError` naming ``field``."""
        if type(value) is not list or len(value) != 3:
            raise FrameError(f"{field} must be a list [x, y, z], got {_brief(value)}")
        x, y, z = value
        lo, hi = self.low, self.high
        # one comparison per coordinate: NaN, infinities and huge integers all fail it
        if (type(x) in _NUMBER and type(y) in _NUMBER and type(z) in _NUMBER
                and lo[0] <= x <= hi[0] and lo[1] <= y <= hi[1] and lo[2] <= z <= hi[2]):
            return [float(x), float(y), float(z)]
        for a, c in enumerate(value):
            if type(c) not in _NUMBER:
                raise FrameError(f"{field} must hold 3 numbers, got {_brief(c)} at {field}[{a}]")
        for a, c in enumerate(value):
            if (type(c) is float and not math.isfinite(c)) or abs(c) > F32_MAX:
                raise FrameError(f"{field} is not finite: " + _bad_number(f"{field}[{a}]", c, self.allowed[a]))
        a = next(a for a, c in enumerate(value) if not lo[a] <= c <= hi[a])
        shown = "[" + ", ".join(_brief(float(c)) for c in value) + "]"
        raise FrameError(f"{label or field} {shown} is out of bounds: "
                         + _bad_number(f"{_AXES[a]}", value[a], self.allowed[a]))


class GroundStation:
    """Turns motion-capture frames into per-UAV position commands (the state of the serve loop).

    See the module docstring for the frame and reply formats, what is accepted and how each
    fault is answered.

    Args:
        runtime: the :class:`~torchrl_ctfde.deploy.SwarmRuntime` that decides.
        margin: how far (metres) outside the world box (the arena) a fix, target, start or
            hazard centre may be before it is out of bounds.
        frame_dt: seconds between frames without ``t`` (default: the scenario's ``dt``).
        max_speed: the largest speed (m/s) a given or estimated velocity may have (default:
            ``4 * u_max`` of the scenario).

    Raises:
        ValueError: ``margin`` is negative or not finite, ``frame_dt`` or ``max_speed`` is not a
            positive finite number.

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
        >>> station.handle_line('{"frame": NaN, "uavs": {}}')["errors"][0][:42]
        'frame is NaN, not a finite number (allowed'
        >>> station.handle_frame({"frame": 2, "uavs": {}})["commands"]["cf1"]["mode"]  # cf1 lost
        'hold'
    """

    def __init__(self, runtime: SwarmRuntime, *, margin: float = 0.5, frame_dt: float | None = None,
                 max_speed: float | None = None):
        self.runtime = runtime
        cfg = runtime.scenario
        margin = float(margin)
        frame_dt = cfg.dt if frame_dt is None else float(frame_dt)
        max_speed = 4.0 * cfg.u_max if max_speed is None else float(max_speed)
        if not (math.isfinite(margin) and margin >= 0):
            raise ValueError(f"margin must be a finite number >= 0 (metres), got {margin}")
        if not (math.isfinite(frame_dt) and frame_dt > 0):
            raise ValueError(f"frame_dt must be a finite number > 0 (seconds), got {frame_dt}")
        if not (math.isfinite(max_speed) and max_speed > 0):
            raise ValueError(f"max_speed must be a finite number > 0 (m/s), got {max_speed}")
        self.margin, self.frame_dt, self.max_speed = margin, frame_dt, max_speed
        self.arena_low, self.arena_high = [float(x) for x in cfg.world_low], [float(x) for x in cfg.world_high]
        self.low = [lo - margin for lo in self.arena_low]  # the validation box
        self.high = [hi + margin for hi in self.arena_high]
        self._box = _Box(self.low, self.high, f"the arena (world box plus the {margin:g} m margin)")
        self._speed_box = _Box([-max_speed] * 3, [max_speed] * 3, "the velocity", f" m/s (max_speed {max_speed:g})")
        self._arena_low_t = torch.tensor(self.arena_low, dtype=torch.float64)
        self._arena_high_t = torch.tensor(self.arena_high, dtype=torch.float64)
        # the state; a frame replaces these objects (never mutates them), so a snapshot is cheap
        self.targets: dict[str, list[float]] = {}
        self.starts: dict[str, list[float]] = {}
        self.last_fix: dict[str, tuple[list[float], float]] = {}  # id -> (position, time)
        self.arrived: dict[str, bool] = {}
        self.path_length: dict[str, float] = {}  # id -> path flown (the neighbour-set layout reads it)
        self.hazards: list[tuple[list[float], float]] = []
        self._clock = 0.0
        self.frames = 0  # lines answered (not part of the state a refused frame leaves alone)
        self._echo: tuple = (None, None)  # the validated frame id and t of the line being answered

    # ------------------------------------------------------------------ state
    def snapshot(self) -> dict:
        """The station's state: roster targets, starts, last fixes, arrival latches, path lengths, hazards, clock.

        A refused frame leaves it unchanged. The objects are the live ones (frames replace them
        rather than mutate them); deep-copy the result to keep it.
        """
        return {"targets": self.targets, "starts": self.starts, "last_fix": self.last_fix,
                "arrived": self.arrived, "path_length": self.path_length, "hazards": self.hazards,
                "clock": self._clock}

    def _restore(self, state: dict) -> None:
        self.targets, self.starts, self.last_fix = state["targets"], state["starts"], state["last_fix"]
        self.arrived, self.hazards, self._clock = state["arrived"], state["hazards"], state["clock"]
        self.path_length = state["path_length"]

    # ------------------------------------------------------------------ parsing
    def _parse_hazards(self, value) -> list[tuple[list[float], float]]:
        if type(value) is not list:
            raise FrameError(f"hazards must be a list of {{'position', 'radius'}}, got {_brief(value)}")
        out = []
        rho_o = self.runtime.scenario.rho_o
        for k, h in enumerate(value):
            if not isinstance(h, dict) or "position" not in h:
                raise FrameError(f"hazards[{k}] must be an object with 'position' and 'radius', got {_brief(h)}")
            _duplicates(h, f"hazards[{k}]")
            pos = self._box.vec3(h["position"], f"hazards[{k}].position")
            r = h.get("radius", rho_o)
            if not (type(r) in _NUMBER and MIN_RADIUS <= r <= F32_MAX):
                raise FrameError(_bad_number(f"hazards[{k}].radius", r, f"a radius of at least {MIN_RADIUS:g} m "
                                             "that the trained scenario admits"))
            r = float(r)
            if r != rho_o:
                try:
                    self.runtime.scenario_for(r)
                except ValueError as err:
                    why = str(err).rstrip(".")
                    raise FrameError(f"hazards[{k}].radius = {r:g} is too large: {why}") from None
            out.append((pos, r))
        return out

    def _parse_points(self, value, field: str) -> dict[str, list[float]]:
        if not isinstance(value, dict):
            raise FrameError(f"{field} must be an object id -> [x, y, z], got {_brief(value)}")
        dup = getattr(value, "duplicates", ())
        if dup:
            raise FrameError(f"{field} lists {', '.join(_brief(k) for k in dup[:5])} more than once")
        box = self._box
        return {str(i): box.vec3(p, f"{field}.{i}") for i, p in value.items()}

    def _header(self, frame: dict) -> list[str]:
        """Validates ``frame`` and ``t`` (into ``self._echo``); returns their errors."""
        errors = []
        frame_id, t = frame.get("frame"), frame.get("t")
        if frame_id is not None and not (
                (type(frame_id) in _NUMBER and -FRAME_ID_MAX <= frame_id <= FRAME_ID_MAX)
                or (type(frame_id) is str and len(frame_id) <= FRAME_ID_CHARS)):
            allowed = f"a number in [-2**53, 2**53] or a string of at most {FRAME_ID_CHARS} characters"
            if type(frame_id) is str:
                errors.append(f"frame must be {allowed}, got a string of {len(frame_id)} characters")
            else:
                errors.append(_bad_number("frame", frame_id, allowed, f32=False) if type(frame_id) in _NUMBER
                              else f"frame must be {allowed}, got {_brief(frame_id)}")
            frame_id = None
        if t is not None and not (type(t) in _NUMBER and -T_MAX <= t <= T_MAX):
            errors.append(_bad_number("t", t, f"[-{T_MAX:g}, {T_MAX:g}] seconds", f32=False))
            t = None
        self._echo = (frame_id, t)
        return errors

    # ------------------------------------------------------------------ frames
    def _clamped(self, p: list[float]) -> list[float]:
        # a hold position: the last good fix, to 1e-6 m like the planned commands, in the arena box
        return [min(max(round(x, 6), lo), hi) for x, lo, hi in zip(p, self.arena_low, self.arena_high)]

    def _hold_all(self, frame_id, t, errors: list[str]) -> dict:
        commands = {
            i: {"position": self._clamped(fix[0]), "velocity": [0.0, 0.0, 0.0], "yaw": 0.0, "mode": "hold"}
            for i, fix in self.last_fix.items()
            if i in self.targets
        }
        return {"frame": frame_id, "t": t, "ok": False, "commands": commands, "errors": errors}

    def handle_line(self, line: str | bytes) -> dict:
        """Answers one input line (see the module docstring); never raises on bad input."""
        self._echo = (None, None)
        try:
            if isinstance(line, (bytes, bytearray)):
                line = line.decode("utf-8")
            frame = _decode(line)
        except UnicodeDecodeError as err:
            self.frames += 1
            return self._hold_all(None, None, [f"line is not UTF-8 text: {err}; holding every UAV"])
        except (ValueError, RecursionError) as err:  # RecursionError: nested too deeply
            self.frames += 1
            return self._hold_all(None, None, [f"malformed JSON: {type(err).__name__}: {err}; holding every UAV"
                                               if isinstance(err, RecursionError) else
                                               f"malformed JSON: {err}; holding every UAV"])
        return self.handle_frame(frame)

    def handle_frame(self, frame) -> dict:
        """Answers one decoded frame (see the module docstring); never raises on bad input."""
        self.frames += 1
        self._echo = (None, None)
        try:
            return self._answer(frame)
        except _Refused as refused:
            return self._hold_all(*self._echo, refused.errors)

    def _answer(self, frame) -> dict:
        if not isinstance(frame, dict):
            raise _Refused([f"frame must be a JSON object, got {_brief(frame)}; holding every UAV"])
        errors = self._header(frame)
        try:
            _duplicates(frame, "the frame")
        except FrameError as err:
            errors.append(str(err))
            dup = frame.duplicates  # an id or time given twice is not echoed: which one is meant?
            self._echo = tuple(None if key in dup else v for key, v in zip(("frame", "t"), self._echo))
        if errors:
            errors[-1] += "; holding every UAV"
            raise _Refused(errors)
        frame_id, t = self._echo
        try:
            hazards = self._parse_hazards(frame["hazards"]) if "hazards" in frame else self.hazards
            new_targets = self._parse_points(frame["targets"], "targets") if "targets" in frame else {}
            new_starts = self._parse_points(frame["starts"], "starts") if "starts" in frame else {}
            uavs = frame.get("uavs", {})
            if not isinstance(uavs, dict):
                raise FrameError(f"uavs must be an object id -> position, got {_brief(uavs)}")
        except FrameError as err:
            raise _Refused([f"{err}; holding every UAV"]) from None
        now = self._clock + self.frame_dt if t is None else float(t)

        # the next state, built aside: committed only once the frame is answered
        targets, arrived = self.targets, self.arrived
        if new_targets:
            targets, arrived = {**targets, **new_targets}, dict(arrived)
            for i, goal in new_targets.items():
                if self.targets.get(i) != goal:
                    arrived[i] = False
        starts = {**self.starts, **new_starts} if new_starts else self.starts

        # per-UAV validation: linear in the entries of the frame
        fixes: dict[str, tuple[list[float], list[float]]] = {}
        dup_ids = set(getattr(uavs, "duplicates", ()))
        box, speed_box, max_speed, last_fix = self._box, self._speed_box, self.max_speed, self.last_fix
        for i, value in uavs.items():
            i = i if type(i) is str else str(i)  # JSON keys are strings; a Python caller's may not be
            try:
                if i in dup_ids:
                    raise FrameError(f"uavs lists {_brief(i)} more than once")
                if isinstance(value, dict):
                    _duplicates(value, f"uavs.{i}")
                    if "position" not in value:
                        raise FrameError(f"uavs.{i} has no 'position'")
                    pos = box.vec3(value["position"], f"uavs.{i}.position", f"uavs.{i} position")
                    vel = value.get("velocity")
                    if vel is not None:
                        vel = speed_box.vec3(vel, f"uavs.{i}.velocity")
                else:
                    pos, vel = box.vec3(value, f"uavs.{i}", f"uavs.{i} position"), None
                if vel is not None:
                    speed = math.sqrt(vel[0] * vel[0] + vel[1] * vel[1] + vel[2] * vel[2])
                    if speed > max_speed:
                        raise FrameError(f"uavs.{i}.velocity has speed {speed:.4g} m/s, above max_speed "
                                         f"{max_speed:g} m/s")
                elif i in last_fix and now > last_fix[i][1]:
                    q, tq = last_fix[i]
                    vel = [(a - b) / (now - tq) for a, b in zip(pos, q)]
                    speed = math.sqrt(vel[0] * vel[0] + vel[1] * vel[1] + vel[2] * vel[2])
                    if speed > max_speed:  # a jump of the fix (or fixes a moment apart), not a flight
                        vel = [x * (max_speed / speed) for x in vel] if math.isfinite(speed) else [0.0, 0.0, 0.0]
                        errors.append(f"uavs.{i}: the velocity estimated from its last two fixes ({now - tq:.3g} s "
                                      f"apart) has speed {speed:.4g} m/s, above max_speed {max_speed:g} m/s; "
                                      "planned with it scaled to max_speed")
                else:
                    vel = [0.0, 0.0, 0.0]
            except FrameError as err:
                if i not in targets:
                    errors.append(str(err))
                elif i in last_fix:
                    errors.append(f"{err}; holding its last position")
                else:
                    errors.append(f"{err}; never seen, no command")
                continue
            fixes[i] = (pos, vel)

        # rows: planned UAVs, then held roster UAVs and foreign UAVs (obstacles only)
        planned, held, foreign = [], [], []
        for i in targets:
            if i in fixes:
                planned.append(i)
            elif i in last_fix:
                held.append(i)
                if i not in uavs:
                    errors.append(f"uavs.{i} missing from frame; holding its last position")
            elif i not in uavs:
                errors.append(f"uavs.{i} missing from frame and never seen; no command")
        for i in fixes:
            if i not in targets:
                foreign.append(i)
                errors.append(f"uavs.{i} is an unknown id (no target); not commanded, treated as an obstacle")

        lengths = self.path_length
        if self.runtime.counts_path:
            lengths = dict(lengths)
            for i, (pos, _) in fixes.items():
                lengths[i] = (lengths.get(i, 0.0) + math.dist(pos, last_fix[i][0])) if i in last_fix else 0.0
            for i, goal in new_targets.items():
                if self.targets.get(i) != goal:
                    lengths[i] = 0.0

        d_com = self.runtime.scenario.d_com
        for i in planned:  # latched, as in the env: a UAV parks on the frame it is first seen inside
            if not arrived.get(i, False) and math.dist(fixes[i][0], targets[i]) < d_com:
                arrived = dict(arrived) if arrived is self.arrived else arrived
                arrived[i] = True
        new_starts_rows = [i for i in planned + held if i not in starts]
        if new_starts_rows:
            starts = dict(starts) if starts is self.starts else starts
            for i in new_starts_rows:
                starts[i] = fixes[i][0] if i in fixes else last_fix[i][0]
        pos_rows = [fixes[i][0] for i in planned] + [last_fix[i][0] for i in held] + [fixes[i][0] for i in foreign]
        vel_rows = ([fixes[i][1] for i in planned] + [[0.0, 0.0, 0.0]] * len(held)
                    + [fixes[i][1] for i in foreign])
        start_rows = [starts[i] for i in planned + held] + pos_rows[len(planned) + len(held):]
        goal_rows = [targets[i] for i in planned + held] + pos_rows[len(planned) + len(held):]
        parked_rows = [arrived.get(i, False) for i in planned] + [True] * (len(held) + len(foreign))
        extra = {}  # the path lengths (a keyword: the hook's signature is kept otherwise)
        if self.runtime.counts_path:
            extra["path_length"] = [lengths.get(i, 0.0) for i in planned + held + foreign]

        commands = {}
        if planned:
            try:
                decision = self._decide(pos_rows, vel_rows, start_rows, goal_rows, parked_rows, hazards, **extra)
                rows = self._guard(decision, len(planned))
            except Exception as err:  # noqa: BLE001 -- refused: nothing of this frame is kept
                why = f"planning failed: {type(err).__name__}: {_message(err)}; holding every UAV"
                raise _Refused([*errors, why]) from None
            # the last guard, like the input's validation one comparison per number: a command
            # inside the arena with a finite velocity goes out as planned (NaN fails every test)
            (xl, yl, zl), (xh, yh, zh), dt = self.arena_low, self.arena_high, self.runtime.scenario.dt
            for r, i in enumerate(planned):
                x, y, z, vx, vy, vz = rows[r]
                mode = "arrived" if parked_rows[r] else "plan"
                if (xl <= x <= xh and yl <= y <= yh and zl <= z <= zh
                        and -F32_MAX <= vx <= F32_MAX and -F32_MAX <= vy <= F32_MAX and -F32_MAX <= vz <= F32_MAX):
                    commands[i] = {"position": [x, y, z], "velocity": [vx, vy, vz], "yaw": 0.0, "mode": mode}
                elif all(math.isfinite(c) for c in rows[r]):  # moved onto the arena's wall: the step to get there
                    cmd = self._clamped([x, y, z])
                    vel = [round((a - b) / dt, 6) for a, b in zip(cmd, pos_rows[r])]
                    commands[i] = {"position": cmd, "velocity": vel, "yaw": 0.0, "mode": mode}
                else:
                    errors.append(f"uavs.{i}: the planner gave a non-finite command; holding its position")
                    commands[i] = {"position": self._clamped(pos_rows[r]), "velocity": [0.0, 0.0, 0.0],
                                   "yaw": 0.0, "mode": "hold"}
        for r, i in enumerate(held, start=len(planned)):
            commands[i] = {"position": self._clamped(pos_rows[r]), "velocity": [0.0, 0.0, 0.0], "yaw": 0.0,
                           "mode": "hold"}

        # commit
        if fixes:
            self.last_fix = {**last_fix, **{i: (p, now) for i, (p, _) in fixes.items()}}
        self.targets, self.starts, self.arrived, self.hazards, self._clock = targets, starts, arrived, hazards, now
        self.path_length = lengths
        return {"frame": frame_id, "t": t, "ok": not errors, "commands": commands, "errors": errors}

    def _guard(self, decision, n: int) -> list:
        """Rows ``[x, y, z, vx, vy, vz]`` of the first ``n`` UAVs' commands, rounded to 1e-6 in
        double (float32 printed in full is mostly noise digits), vectorised."""
        return torch.round(torch.cat([decision.command[:n], decision.velocity[:n]], -1).double(), decimals=6).tolist()

    def _decide(self, pos, vel, start, goal, parked, hazards, path_length=None):
        rt = self.runtime
        if hazards:  # numpy builds tensors from lists several times faster than torch.tensor
            hz = torch.from_numpy(np.array([h[0] for h in hazards], dtype=np.float32))
            radii = {h[1] for h in hazards}
            if len(radii) == 1:  # one size for all: a number (the trained one keeps the compiled decision)
                radius = radii.pop()
                radius = None if radius == rt.scenario.rho_o else radius
            else:
                radius = torch.tensor([h[1] for h in hazards], dtype=torch.float64)
        else:
            hz, radius = torch.zeros(0, 3), None
        p, v, s, g = torch.from_numpy(np.array([pos, vel, start, goal], dtype=np.float32)).unbind(0)
        if path_length is not None:  # the station's count, never the runtime's (its rows change per frame)
            path_length = torch.from_numpy(np.array(path_length, dtype=np.float32))
        return rt.act(p, v, s, g, hz, hazard_radius=radius, parked=torch.from_numpy(np.array(parked, dtype=bool)),
                      path_length=path_length, validate=False)

    def serve(self, lines: Iterable[str | bytes], out: TextIO, log: TextIO | None = None) -> int:
        """Answers every non-blank line of ``lines`` on ``out`` (flushed per frame); returns the count.

        Each line, from decoding to writing its reply, runs inside one error boundary: an
        unexpected exception restores the state from before the line, is answered as a refused
        frame (every UAV holds; the error is ``internal error: <type>: <message>``) and logged as
        one line on ``log``, and the loop goes on.

        Args:
            lines: the frames, ``str`` or UTF-8 ``bytes`` lines.
            out: where the replies go, one JSON line each.
            log: where internal errors are logged (default: ``sys.stderr``).

        Returns:
            the number of replies written.

        Raises:
            Exception: whatever writing to ``out`` raised (the reader has gone: nothing more can
                be answered), after a log line.
        """
        log = sys.stderr if log is None else log
        count = 0
        for line in lines:
            if not line.strip():
                continue
            count += 1
            state = self.snapshot()
            try:
                text = _dumps(self.handle_line(line)) + "\n"
            except Exception as err:  # noqa: BLE001 -- a bug must not take the swarm's ground station down
                self._restore(state)
                text = self._internal_error(err, count, log)
            try:
                out.write(text)
                out.flush()
            except Exception as err:
                _log(log, f"serve: line {count}: cannot write the reply ({type(err).__name__}: "
                          f"{_message(err)}); stopping")
                raise
        return count

    def _internal_error(self, err: Exception, count: int, log: TextIO) -> str:
        what = f"{type(err).__name__}: {_message(err)}"
        _log(log, f"serve: line {count}: internal error: {what}")
        message = f"internal error: {what}; holding every UAV"
        try:
            frame_id, t = self._echo
            return _dumps(self._hold_all(frame_id, t, [message])) + "\n"
        except Exception:  # noqa: BLE001 -- even the state cannot be shown: no command at all
            return _dumps({"frame": None, "t": None, "ok": False, "commands": {}, "errors": [message]}) + "\n"


def _message(err: BaseException, limit: int = 300) -> str:
    """``str(err)`` on one line, at most ``limit`` characters (and never raising)."""
    try:
        text = str(err)
    except Exception:  # noqa: BLE001 -- a broken __str__
        text = f"<{type(err).__name__} with an unprintable message>"
    text = " ".join(text.split())
    return text if len(text) <= limit else text[:limit] + "..."


def _log(log: TextIO, line: str) -> None:
    try:
        print(line, file=log, flush=True)
    except Exception:  # noqa: BLE001, S110 -- a closed stderr must not end the loop either
        pass


def _count(text: str, what: str, low: int = 1) -> int:
    if not (text.strip().isdigit() and int(text) >= low):
        raise argparse.ArgumentTypeError(f"must be an integer >= {low} ({what}), got {text!r}")
    return int(text)


def _horizon(text: str) -> int:
    return _count(text, "imagined steps")


def _uavs(text: str) -> int:
    return _count(text, "planned UAVs")


def _number(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        return math.nan


def _unit_interval(text: str) -> float:
    """A number in ``(0, 1]``: ``--gamma``, ``--safety-rate``."""
    value = _number(text)
    if not 0 < value <= 1:
        raise argparse.ArgumentTypeError(f"must be a number in (0, 1], got {text!r}")
    return value


def _safety_margin(text: str) -> float:
    cfg = ScenarioConfig()
    high = cfg.d_nei - max(cfg.rho_ij, cfg.rho_ik)
    margin = _number(text)
    if not 0 <= margin <= high:
        raise argparse.ArgumentTypeError(f"must be a number in [0, {high:g}] (metres beyond the contact distance, "
                                         f"within d_nei), got {text!r}")
    return margin


def _refine_grid(text: str) -> int:
    return _count(text, "values per action component", low=2)


def _actions(text: str) -> list[list[float]]:
    """``"psi,theta,phi;..."`` as ``[A, 3]`` numbers, each in the action box."""
    try:
        rows = [[float(c) for c in row.split(",")] for row in text.split(";")]
    except ValueError:
        rows = []
    if not rows or any(len(row) != 3 for row in rows):
        raise argparse.ArgumentTypeError(f"must be 'psi,theta,phi;psi,theta,phi;...' (3 numbers per action), "
                                         f"got {text!r}")
    for k, row in enumerate(rows):
        if not all(ACTION_LOW <= c <= ACTION_HIGH for c in row):
            raise argparse.ArgumentTypeError(f"action {k} {row} is outside the action box "
                                             f"[{ACTION_LOW:g}, {ACTION_HIGH:g}]^3")
    return rows


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point (``python -m torchrl_ctfde.deploy.serve --help``).

    Every option is checked before the station reads a frame; a bad one exits with status 2 and
    a message naming it.

    Returns:
        0 at the end of the input; 1 when stdout could not be written (the reader has gone).
    """
    parser = argparse.ArgumentParser(
        prog="python -m torchrl_ctfde.deploy.serve",
        description="Read motion-capture frames (JSON lines) on stdin, write per-UAV position commands on stdout.",
    )
    flown = parser.add_mutually_exclusive_group(required=True)
    flown.add_argument("--policy", help="policy file written by torchrl_ctfde.deploy.export_policy")
    flown.add_argument("--planner", choices=["lookahead"],
                       help="fly a planner instead of a policy file: the lookahead IFDS MPC")
    parser.add_argument("--horizon", type=_horizon, default=None, help="lookahead: imagined steps (default 10)")
    parser.add_argument("--actions", type=_actions, default=None,
                        help="lookahead: candidate actions 'psi,theta,phi;...' (default: the 27 of {0.1, 1.55, 3.0}^3)")
    parser.add_argument("--gamma", type=_unit_interval, default=None, help="lookahead: discount in (0, 1] (default 1)")
    parser.add_argument("--safety-margin", type=_safety_margin, default=None,
                        help="lookahead: the separation barrier's margin to moving neighbours, metres (default: no barrier)")
    parser.add_argument("--safety-rate", type=_unit_interval, default=None,
                        help="lookahead with --safety-margin: the barrier's rate in (0, 1] (default 0.5)")
    parser.add_argument("--refine-grid", type=_refine_grid, default=None,
                        help="lookahead with --safety-margin: the UAVs with no safe candidate also search the "
                             "N^3 grid of the action box (e.g. 5)")
    parser.add_argument("--margin", type=float, default=0.5,
                        help="metres outside the world box before a fix, target, start or hazard is out of bounds")
    parser.add_argument("--frame-dt", type=float, default=None,
                        help="seconds between frames without 't' (default: scenario dt)")
    parser.add_argument("--max-speed", type=float, default=None,
                        help="largest speed (m/s) of a given or estimated velocity (default: 4 u_max of the scenario)")
    parser.add_argument("--central", action="store_true",
                        help="every UAV is an obstacle of every other (CTPDE planner)")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--compile", action="store_true",
                        help="torch.compile the decision (several times faster; compiled at start-up, tens of seconds)")
    parser.add_argument("--uavs", type=_uavs, default=None,
                        help="with --planner lookahead --compile: the swarm size compiled for at start-up")
    parser.add_argument("--decision", default=None,
                        help="the policy's decision compiled ahead of time (torchrl_ctfde.deploy.compile_decision)")
    args = parser.parse_args(argv)
    passed_on = ("horizon", "actions", "gamma", "safety_margin", "safety_rate")  # SwarmRuntime.lookahead's own
    lookahead_options = (*passed_on, "refine_grid")
    planner_options = [f"--{k.replace('_', '-')}" for k in lookahead_options if getattr(args, k) is not None]
    if args.planner is None and planner_options:
        parser.error(f"argument {planner_options[0]}: only with --planner lookahead")
    for k in ("safety_rate", "refine_grid"):
        if getattr(args, k) is not None and args.safety_margin is None:
            parser.error(f"argument --{k.replace('_', '-')}: only with --safety-margin (the separation barrier)")
    if args.planner is not None and args.decision:
        parser.error("argument --decision: a policy file's decision compiled ahead of time, not allowed with --planner")
    if args.planner is not None and args.compile and args.uavs is None:
        parser.error("argument --compile: with --planner lookahead, give --uavs N (the swarm size it compiles for)")
    if args.uavs is not None and not (args.planner is not None and args.compile):
        parser.error("argument --uavs: only with --planner lookahead --compile")
    torch.set_num_threads(args.threads)
    if args.planner is not None:
        options = {k: getattr(args, k) for k in passed_on if getattr(args, k) is not None}
        if args.refine_grid is not None:
            options["refine_actions"] = action_grid(args.refine_grid)
        runtime = SwarmRuntime.lookahead(mode="ctpde" if args.central else "ctfde", compile=args.compile, **options)
    else:
        runtime = SwarmRuntime.load(args.policy, local=False if args.central else None, compile=args.compile,
                                    decision=args.decision)
    if args.compile:
        seconds = runtime.warmup(**({} if args.uavs is None else {"n_uavs": args.uavs}))
        print(f"serve: decision compiled in {seconds:.1f} s", file=sys.stderr, flush=True)
    try:
        station = GroundStation(runtime, margin=args.margin, frame_dt=args.frame_dt, max_speed=args.max_speed)
    except ValueError as err:
        parser.error(str(err))
    # bytes in: a line that is not UTF-8 is one refused frame, not a decoding error of the stream
    try:
        station.serve(sys.stdin.buffer, sys.stdout)
    except Exception:  # noqa: BLE001 -- stdout is gone (logged by serve): no reply can be delivered any more
        try:  # so that the interpreter's final flush of stdout does not fail again
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
        except Exception:  # noqa: BLE001, S110 -- best effort
            pass
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
