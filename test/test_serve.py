"""torchrl_ctfde.deploy.serve: a ground station that no frame can kill (issue 14).

Specific tests with the inputs of the issue (float32 overflow, unchecked echoes, duplicate ids,
targets outside the arena, huge integers, the error boundary, the real process over stdin), and a
hypothesis property test feeding random and mutated frames into the station in-process.
"""
import copy
import io
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from torchrl_ctfde.deploy import Decision, SwarmRuntime, UAVRuntime, export_policy, make_checkpoint
from torchrl_ctfde.deploy.serve import GroundStation
from torchrl_ctfde.modules.actor_critic import make_actor

REPO = Path(__file__).resolve().parent.parent
HUGE = int("9" * 400)  # a 400-digit integer
ARENA_LOW, ARENA_HIGH = (-5.0, -5.0, 0.0), (5.0, 5.0, 4.0)  # the default scenario's world box
IDS = [f"cf{i}" for i in range(6)]
START = {i: [-4.0, -2.5 + k, 2.0] for k, i in enumerate(IDS)}
GOAL = {i: [4.0, -2.5 + k, 2.0] for k, i in enumerate(IDS)}
HAZARDS = [{"position": [0.0, 0.0, 2.0], "radius": 0.5}]


pytestmark = pytest.mark.usefixtures("one_thread")


def _checkpoint():
    torch.manual_seed(0)
    return make_checkpoint(make_actor(32, num_cells=[16]), observation_dim=32, num_cells=[16], mean_field=None,
                           scenario={})


@pytest.fixture(scope="module")
def runtime():
    return SwarmRuntime.from_checkpoint(_checkpoint())


@pytest.fixture(scope="module")
def policy_file(tmp_path_factory):
    return export_policy(_checkpoint(), tmp_path_factory.mktemp("serve") / "policy.pt2")


def _no_constant(name):
    raise ValueError(f"non-JSON-compliant number {name} in a reply")


def _strict(text):
    """A reply line parsed as strict JSON: NaN and infinities are refused."""
    return json.loads(text, parse_constant=_no_constant)


def _primed(runtime, **kwargs):
    station = GroundStation(runtime, **kwargs)
    reply = station.handle_line(json.dumps({"frame": 0, "t": 0.0, "uavs": START, "targets": GOAL,
                                            "hazards": HAZARDS}))
    assert reply["ok"], reply["errors"]
    return station


def _state(station):
    """A deep copy of the station's state, fast (tuples become lists)."""
    return json.loads(json.dumps(station.snapshot()))


def _in_arena(p):
    return all(lo <= x <= hi for x, lo, hi in zip(p, ARENA_LOW, ARENA_HIGH))


def _assert_reply(reply):
    """Every reply: strict JSON, finite numbers, commands inside the arena, ok iff no errors."""
    reply = _strict(json.dumps(reply))  # raises on NaN / Infinity
    assert set(reply) == {"frame", "t", "ok", "commands", "errors"}
    assert reply["ok"] is (not reply["errors"])
    assert all(isinstance(e, str) for e in reply["errors"])
    for i, c in reply["commands"].items():
        assert c["mode"] in ("plan", "arrived", "hold"), (i, c)
        assert len(c["position"]) == 3 and len(c["velocity"]) == 3
        assert all(math.isfinite(x) for x in c["position"] + c["velocity"]), (i, c)
        assert _in_arena(c["position"]), (i, c)
    return reply


def _refused(reply, before, station):
    """A refused frame: every known UAV holds where it was, the state is unchanged."""
    assert not reply["ok"] and reply["errors"][-1].endswith("holding every UAV"), reply["errors"]
    assert all(c["mode"] == "hold" for c in reply["commands"].values())
    assert set(reply["commands"]) == {i for i in before["last_fix"] if i in before["targets"]}
    assert _state(station) == before


# ---------------------------------------------------------------------- 1. float32, echoes
ISSUE_FRAME = ('{"frame": 9019, "t": 7.6, "uavs": {"cf1": {"position": [1.68, 0.18, 2.7], "velocity": [1e300, 0, 0]}, '
               '"cf0": [-4.0, -2.5, 2.0], "cf2": [-4.0, -0.5, 2.0], "cf3": [-4.0, 0.5, 2.0], "cf4": [-4.0, 1.5, 2.0], '
               '"cf5": [-4.0, 2.5, 2.0]}}')


def test_float32_overflowing_velocity_holds_that_uav_only(runtime):
    station = _primed(runtime)
    before = _state(station)
    reply = _assert_reply(station.handle_line(ISSUE_FRAME))
    assert reply["frame"] == 9019 and reply["t"] == 7.6 and not reply["ok"]
    assert len(reply["errors"]) == 1 and reply["errors"][0].startswith("uavs.cf1.velocity is not finite")
    assert "uavs.cf1.velocity[0] = 1e+300 is not finite in float32" in reply["errors"][0]
    assert reply["commands"]["cf1"] == {"position": START["cf1"], "velocity": [0.0, 0.0, 0.0], "yaw": 0.0,
                                        "mode": "hold"}
    assert all(reply["commands"][i]["mode"] == "plan" for i in IDS if i != "cf1")
    assert _state(station)["last_fix"]["cf1"] == before["last_fix"]["cf1"]  # the bad fix is not kept


@pytest.mark.parametrize("value", ["1e300", "-3.5e38", "1e39", "NaN", "Infinity", "-Infinity"])
@pytest.mark.parametrize("field, line, named", [
    ("position", '{"uavs": {"cf2": {"position": [V, 0.0, 2.0]}}}', "uavs.cf2.position[0]"),
    ("list", '{"uavs": {"cf2": [-4.0, V, 2.0]}}', "uavs.cf2[1]"),
    ("velocity", '{"uavs": {"cf2": {"position": [-4.0, -0.5, 2.0], "velocity": [0.0, 0.0, V]}}}',
     "uavs.cf2.velocity[2]"),
])
def test_non_finite_in_float32_fix_is_a_per_uav_error(runtime, field, line, named, value):
    station = _primed(runtime)
    reply = _assert_reply(station.handle_line(line.replace("V", value)))
    assert named in reply["errors"][0] and "not finite" in reply["errors"][0], reply["errors"]
    assert reply["commands"]["cf2"]["mode"] == "hold" and reply["commands"]["cf2"]["position"] == START["cf2"]


@pytest.mark.parametrize("value", ["1e300", "-1e39", "NaN", "Infinity", str(HUGE)])
@pytest.mark.parametrize("line, named", [
    ('{"targets": {"cf0": [4.0, V, 2.0]}}', "targets.cf0[1]"),
    ('{"starts": {"cf4": [V, 0.0, 2.0]}}', "starts.cf4[0]"),
    ('{"hazards": [{"position": [0.0, 0.0, 2.0]}, {"position": [1.0, 1.0, V]}]}', "hazards[1].position[2]"),
    ('{"hazards": [{"position": [0.0, 0.0, 2.0], "radius": V}]}', "hazards[0].radius"),
])
def test_non_finite_in_float32_shared_field_refuses_the_frame(runtime, line, named, value):
    station = _primed(runtime)
    before = _state(station)
    reply = _assert_reply(station.handle_line(line.replace("V", value)))
    assert named in reply["errors"][0], reply["errors"]
    _refused(reply, before, station)


@pytest.mark.parametrize("key", ["frame", "t"])
@pytest.mark.parametrize("value", ["NaN", "Infinity", "-Infinity", "1e300", str(HUGE), "true", "[1]", '{"a": 1}'])
def test_frame_id_and_time_are_validated_before_they_are_echoed(runtime, key, value):
    station = _primed(runtime)
    before = _state(station)
    other = {"frame": '"t": 0.1', "t": '"frame": 7'}[key]
    line = f'{{"{key}": {value}, {other}, "uavs": {{"cf0": [-4.0, -2.5, 2.0]}}}}'
    reply = _assert_reply(station.handle_line(line))
    assert reply[key] is None and reply["errors"][0].startswith(key), reply["errors"]
    assert reply["frame" if key == "t" else "t"] == (7 if key == "t" else 0.1)  # the valid one is echoed
    _refused(reply, before, station)


def test_issue_frames_in_the_serve_loop_give_strict_json(runtime):
    station = _primed(runtime)
    lines = [ISSUE_FRAME, '{"frame": NaN, "uavs": {}}', '{"frame": Infinity, "uavs": {}}',
             '{"frame": 1, "t": NaN}', '{"frame": 2, "uavs": {"cf0": [1e400, 0, 2]}}']
    out, log = io.StringIO(), io.StringIO()
    assert station.serve(lines, out, log) == len(lines)
    replies = [_strict(text) for text in out.getvalue().splitlines()]
    assert len(replies) == len(lines) and not any(r["ok"] for r in replies)
    assert log.getvalue() == ""  # bad input is not an internal error


# ---------------------------------------------------------------------- 2. duplicates
def test_duplicate_uav_id_holds_it_and_names_it(runtime):
    station = _primed(runtime)
    before = _state(station)
    line = ('{"frame": 1, "t": 0.1, "uavs": {"cf3": [-4.0, 0.5, 2.5], "cf0": [-3.9, -2.5, 2.0], '
            '"cf1": [-3.9, -1.5, 2.0], "cf2": [-3.9, -0.5, 2.0], "cf4": [-3.9, 1.5, 2.0], "cf5": [-3.9, 2.5, 2.0], '
            '"cf3": [-3.0, 1.2, 2.5]}}')
    reply = _assert_reply(station.handle_line(line))
    assert reply["errors"] == ['uavs lists "cf3" more than once; holding its last position']
    assert reply["commands"]["cf3"] == {"position": START["cf3"], "velocity": [0.0, 0.0, 0.0], "yaw": 0.0,
                                        "mode": "hold"}
    assert all(reply["commands"][i]["mode"] == "plan" for i in IDS if i != "cf3")
    assert _state(station)["last_fix"]["cf3"] == before["last_fix"]["cf3"]
    assert station.last_fix["cf0"][0] == [-3.9, -2.5, 2.0]  # the others' fixes are kept


@pytest.mark.parametrize("line, named", [
    ('{"uavs": {"cf1": {"position": [-4.0, -1.5, 2.0], "position": [0.0, 0.0, 2.0]}}}', 'uavs.cf1 has the key "position"'),
])
def test_duplicate_key_in_a_fix_is_a_per_uav_error(runtime, line, named):
    station = _primed(runtime)
    reply = _assert_reply(station.handle_line(line))
    assert named in reply["errors"][0] and reply["commands"]["cf1"]["mode"] == "hold"


@pytest.mark.parametrize("line, named", [
    ('{"targets": {"cf1": [4.0, 0.0, 2.0], "cf1": [3.0, 0.0, 2.0]}}', 'targets lists "cf1" more than once'),
    ('{"starts": {"cf2": [-4.0, 0.0, 2.0], "cf2": [-4.0, 0.0, 2.0]}}', 'starts lists "cf2" more than once'),
    ('{"hazards": [{"position": [0.0, 0.0, 2.0], "radius": 0.5, "radius": 0.9}]}',
     'hazards[0] has the key "radius" more than once'),
    ('{"uavs": {}, "uavs": {"cf0": [-4.0, -2.5, 2.0]}}', 'the frame has the key "uavs" more than once'),
    ('{"frame": 3, "frame": 4, "uavs": {}}', 'the frame has the key "frame" more than once'),
])
def test_duplicate_key_in_a_shared_field_refuses_the_frame(runtime, line, named):
    station = _primed(runtime)
    before = _state(station)
    reply = _assert_reply(station.handle_line(line))
    assert named in reply["errors"][0], reply["errors"]
    assert reply["frame"] is None
    _refused(reply, before, station)


# ---------------------------------------------------------------------- 3. the arena
def test_target_outside_the_arena_is_refused(runtime):
    station = GroundStation(runtime)
    before = _state(station)
    reply = _assert_reply(station.handle_line('{"frame": 0, "t": 0.0, "uavs": {"cf0": [4.6, 0, 2]}, '
                                              '"targets": {"cf0": [40, 0, 2]}}'))
    assert reply["errors"] == [(
        "targets.cf0 [40.0, 0.0, 2.0] is out of bounds: x = 40 is out of range (allowed: the arena (world box plus "
        "the 0.5 m margin) x range [-5.5, 5.5]); holding every UAV")]
    _refused(reply, before, station)
    # later frames: cf0 has no target, so it is never commanded (and never leaves the box)
    for k in range(1, 20):
        reply = _assert_reply(station.handle_line(json.dumps({"frame": k, "t": 0.1 * k, "uavs": {"cf0": [4.6, 0, 2]}})))
        assert reply["commands"] == {} and "unknown id" in reply["errors"][0]


@pytest.mark.parametrize("line, named", [
    ('{"starts": {"cf0": [-4.0, 5.6, 2.0]}}', "starts.cf0 [-4.0, 5.6, 2.0] is out of bounds: y = 5.6"),
    ('{"hazards": [{"position": [0.0, 0.0, -0.6]}]}', "hazards[0].position [0.0, 0.0, -0.6] is out of bounds: z"),
    ('{"targets": {"cf5": [4.0, 2.5, 4.51]}}', "targets.cf5 [4.0, 2.5, 4.51] is out of bounds: z = 4.51"),
])
def test_start_hazard_target_outside_the_margin_refuse_the_frame(runtime, line, named):
    station = _primed(runtime)
    before = _state(station)
    reply = _assert_reply(station.handle_line(line))
    assert reply["errors"][0].startswith(named), reply["errors"]
    _refused(reply, before, station)


def test_commands_never_leave_the_arena(runtime):
    # the issue's geometry with a target inside the margin: the UAV flies up to the wall, no further
    station = GroundStation(runtime)
    p = [4.6, 0.0, 2.0]
    for k in range(40):
        frame = {"frame": k, "t": round(0.1 * k, 6), "uavs": {"cf0": p}}
        if k == 0:
            frame["targets"] = {"cf0": [5.45, 0.0, 2.0]}
        reply = _assert_reply(station.handle_line(json.dumps(frame)))
        cmd = reply["commands"]["cf0"]
        assert cmd["position"][0] <= 5.0
        p = cmd["position"]
    assert cmd["position"][0] == 5.0 and cmd["mode"] == "arrived"  # within d_com of the target at the wall
    # a fix inside the margin is accepted, and the command brings the UAV back into the box
    reply = _assert_reply(GroundStation(runtime).handle_line(json.dumps(
        {"uavs": {"cf0": [5.3, 0.0, 2.0]}, "targets": {"cf0": [5.4, 0.0, 2.0]}})))
    assert reply["ok"] and reply["commands"]["cf0"]["position"] == [5.0, 0.0, 2.0]
    assert reply["commands"]["cf0"]["velocity"][0] == pytest.approx(-3.0)  # (5.0 - 5.3) / dt


def test_last_guard_holds_non_finite_commands_and_clamps_the_rest(runtime):
    class Wild(GroundStation):
        def _decide(self, pos, vel, start, goal, parked, hazards):
            d = super()._decide(pos, vel, start, goal, parked, hazards)
            command = d.command.clone()
            command[0] = float("nan")
            command[1] = torch.tensor([1e30, -1e30, 9.0])
            return Decision(command, d.velocity, d.action, d.observation)

    station = _primed(runtime)
    wild = Wild(runtime)
    wild._restore(copy.deepcopy(station.snapshot()))
    reply = _assert_reply(wild.handle_line(json.dumps({"uavs": START})))
    assert reply["errors"] == ["uavs.cf0: the planner gave a non-finite command; holding its position"]
    assert reply["commands"]["cf0"]["mode"] == "hold" and reply["commands"]["cf0"]["position"] == START["cf0"]
    assert reply["commands"]["cf1"]["position"] == [5.0, -5.0, 4.0]
    assert reply["commands"]["cf1"]["velocity"] == pytest.approx([90.0, -35.0, 20.0])  # the clamped step / dt


def test_estimated_velocity_above_max_speed_is_scaled_and_reported(runtime):
    station = _primed(runtime)
    jump = {**START, "cf2": [-2.0, -0.5, 2.0]}  # 2 m in 1e-6 s: a jump of the fix, not a flight
    reply = _assert_reply(station.handle_line(json.dumps({"t": 1e-6, "uavs": jump})))
    assert len(reply["errors"]) == 1 and reply["errors"][0].startswith("uavs.cf2: the velocity estimated")
    assert "scaled to max_speed" in reply["errors"][0] and reply["commands"]["cf2"]["mode"] == "plan"
    with pytest.raises(ValueError, match="max_speed must be a finite number > 0"):
        GroundStation(runtime, max_speed=float("nan"))
    with pytest.raises(ValueError, match="margin must be a finite number >= 0"):
        GroundStation(runtime, margin=-1.0)


# ---------------------------------------------------------------------- huge integers
@pytest.mark.parametrize("line, named", [
    ('{"uavs": {"cf0": [H, 0.0, 2.0]}}', "uavs.cf0[0]"),
    ('{"uavs": {"cf0": {"position": [-4.0, -2.5, 2.0], "velocity": [0, -H, 0]}}}', "uavs.cf0.velocity[1]"),
    ('{"targets": {"cf0": [4.0, 0.0, H]}}', "targets.cf0[2]"),
    ('{"starts": {"cf0": [H, 0.0, 2.0]}}', "starts.cf0[0]"),
    ('{"hazards": [{"position": [H, 0.0, 2.0]}]}', "hazards[0].position[0]"),
    ('{"hazards": [{"position": [0.0, 0.0, 2.0], "radius": H}]}', "hazards[0].radius"),
    ('{"frame": H}', "frame"),
    ('{"t": -H}', "t"),
])
def test_huge_integer_names_the_field(runtime, line, named):
    station = _primed(runtime)
    out = io.StringIO()
    station.serve([line.replace("H", str(HUGE))], out, io.StringIO())
    reply = _assert_reply(_strict(out.getvalue()))
    assert named in reply["errors"][0] and "an integer of 400 digits" in reply["errors"][0], reply["errors"]
    assert not any("internal error" in e for e in reply["errors"])


# ---------------------------------------------------------------------- 4. the error boundary
def test_unexpected_exception_is_one_reply_one_log_line_and_no_change(runtime):
    class Buggy(GroundStation):
        bug = True

        def _answer(self, frame):
            if self.bug:
                self.targets = {"ghost": [0.0, 0.0, 2.0]}  # a half-done change, then a bug
                raise RuntimeError("boom\nsecond line")
            return super()._answer(frame)

    station = Buggy(runtime)
    station._restore(copy.deepcopy(_primed(runtime).snapshot()))
    before = _state(station)
    out, log = io.StringIO(), io.StringIO()
    assert station.serve(['{"frame": 5, "t": 0.5, "uavs": {}}', "   ", '{"frame": 6}'], out, log) == 2
    replies = [_strict(text) for text in out.getvalue().splitlines()]
    assert len(replies) == 2
    for r in replies:
        assert r["frame"] is None and not r["ok"]
        assert r["errors"] == ["internal error: RuntimeError: boom second line; holding every UAV"]
        assert set(r["commands"]) == set(IDS) and all(c["mode"] == "hold" for c in r["commands"].values())
    assert log.getvalue().splitlines() == ["serve: line 1: internal error: RuntimeError: boom second line",
                                           "serve: line 2: internal error: RuntimeError: boom second line"]
    assert _state(station) == before
    station.bug = False  # the loop goes on
    station.serve([json.dumps({"uavs": START})], out, log)
    assert _strict(out.getvalue().splitlines()[-1])["ok"]


def test_reply_that_is_not_json_compliant_becomes_an_internal_error(runtime):
    class Leaky(GroundStation):
        def handle_line(self, line):
            reply = super().handle_line(line)
            reply["t"] = float("nan")  # a bug: the reply cannot be written as strict JSON
            return reply

    station = Leaky(runtime)
    out, log = io.StringIO(), io.StringIO()
    station.serve(['{"frame": 1}'], out, log)
    reply = _strict(out.getvalue())
    assert reply["errors"][0].startswith("internal error: ValueError: Out of range float values are not JSON")
    assert reply["errors"][0].endswith("; holding every UAV")
    assert reply["frame"] == 1 and len(log.getvalue().splitlines()) == 1


def test_planning_failure_refuses_the_frame(runtime):
    class Failing(GroundStation):
        def _decide(self, *args):
            raise RuntimeError("no decision")

    station = Failing(runtime)
    before = _state(station)
    reply = _assert_reply(station.handle_line(json.dumps({"uavs": START, "targets": GOAL})))
    assert reply["errors"] == ["planning failed: RuntimeError: no decision; holding every UAV"]
    _refused(reply, before, station)  # not even the targets are kept


def test_a_failing_output_stops_the_loop_after_a_log_line(runtime):
    class Closed(io.StringIO):
        def write(self, text):
            raise BrokenPipeError(32, "Broken pipe")

    log = io.StringIO()
    with pytest.raises(BrokenPipeError):
        GroundStation(runtime).serve(['{"frame": 1}', '{"frame": 2}'], Closed(), log)
    assert log.getvalue().startswith("serve: line 1: cannot write the reply (BrokenPipeError")


# ---------------------------------------------------------------------- the real process
def test_serve_process_keeps_answering_malformed_lines(policy_file):
    good = [json.dumps({"frame": 100 + k, "t": round(0.1 * k, 6), "uavs": {i: [p[0] + 0.1 * k, p[1], p[2]]
                                                                        for i, p in START.items()}})
            for k in range(1, 8)]
    bad = [
        ISSUE_FRAME,
        '{"frame": NaN, "t": 0.2, "uavs": {}}',
        '{"frame": Infinity, "t": 0.2, "uavs": {}}',
        '{"frame": 3, "t": 0.3, "uavs": {"cf3": [-4.0, 0.5, 2.5], "cf3": [-3.0, 1.2, 2.5]}}',
        '{"frame": 4, "t": 0.4, "uavs": {"cf0": [4.6, 0, 2]}, "targets": {"cf0": [40, 0, 2]}}',
        '{"frame": 5, "t": 0.5, "uavs": {"cf0": [H, 0, 2]}}'.replace("H", str(HUGE)),
        "[" * 100_000,
        "\xff not utf-8",  # written as a stray byte below
    ]
    lines = [json.dumps({"frame": 0, "t": 0.0, "uavs": START, "targets": GOAL, "hazards": HAZARDS})]
    for k in range(max(len(good), len(bad))):
        lines += bad[k:k + 1] + ([""] if k % 3 == 0 else []) + good[k:k + 1]  # and a few blank lines
    data = "\n".join(lines).encode().replace("\xff".encode(), b"\xff") + b"\n"
    proc = subprocess.run([sys.executable, "-m", "torchrl_ctfde.deploy.serve", "--policy", str(policy_file)],
                          input=data, capture_output=True, timeout=120, cwd=REPO, check=False)
    assert proc.returncode == 0, proc.stderr.decode()
    assert b"Traceback" not in proc.stderr and b"internal error" not in proc.stderr, proc.stderr.decode()
    replies = [_strict(text) for text in proc.stdout.decode("ascii").splitlines()]
    assert len(replies) == sum(1 for line in lines if line.strip())
    for r in replies:
        _assert_reply(r)
    by_frame = {r["frame"]: r for r in replies}
    assert all(by_frame[100 + k]["commands"]["cf0"]["mode"] == "plan" for k in range(1, 8))  # it kept planning
    assert by_frame[107]["ok"], by_frame[107]["errors"]
    assert by_frame[None]["errors"][0].startswith(("frame is NaN", "frame is Infinity", "malformed", "line is not"))


# ---------------------------------------------------------------------- the lookahead planner
@pytest.mark.parametrize("argv, named", [
    (["--planner", "astar"], "argument --planner: invalid choice: 'astar'"),
    (["--planner", "lookahead", "--horizon", "0"], "argument --horizon: must be an integer >= 1"),
    (["--planner", "lookahead", "--horizon", "2.5"], "argument --horizon: must be an integer >= 1"),
    (["--planner", "lookahead", "--actions", "0.1,1,3.5"],
     "argument --actions: action 0 [0.1, 1.0, 3.5] is outside the action box [0.1, 3]^3"),
    (["--planner", "lookahead", "--actions", "1,1,1;0.05,1,1"], "argument --actions: action 1 [0.05, 1.0, 1.0]"),
    (["--planner", "lookahead", "--actions", "1,1,nan"], "argument --actions: action 0 [1.0, 1.0, nan] is outside"),
    (["--planner", "lookahead", "--actions", "1,1;2,2,2"], "argument --actions: must be 'psi,theta,phi;"),
    (["--planner", "lookahead", "--actions", "a,b,c"], "argument --actions: must be 'psi,theta,phi;"),
    (["--planner", "lookahead", "--actions", ""], "argument --actions: must be 'psi,theta,phi;"),
    (["--planner", "lookahead", "--gamma", "0"], "argument --gamma: must be a number in (0, 1]"),
    (["--planner", "lookahead", "--policy", "policy.pt2"], "argument --policy: not allowed with argument --planner"),
    (["--policy", "policy.pt2", "--horizon", "3"], "argument --horizon: only with --planner lookahead"),
    (["--planner", "lookahead", "--decision", "decision.pt2"], "argument --decision: a policy file's decision"),
    (["--planner", "lookahead", "--compile"], "argument --compile: with --planner lookahead, give --uavs N"),
    (["--planner", "lookahead", "--compile", "--uavs", "0"], "argument --uavs: must be an integer >= 1"),
    (["--planner", "lookahead", "--uavs", "6"], "argument --uavs: only with --planner lookahead --compile"),
    (["--planner", "lookahead", "--safety-margin", "1.5"], "argument --safety-margin: must be a number in [0, 1.3]"),
    (["--planner", "lookahead", "--safety-margin", "x"], "argument --safety-margin: must be a number in [0, 1.3]"),
    (["--planner", "lookahead", "--safety-margin", "0.1", "--safety-rate", "0"],
     "argument --safety-rate: must be a number in (0, 1]"),
    (["--planner", "lookahead", "--safety-rate", "0.5"], "argument --safety-rate: only with --safety-margin"),
    (["--planner", "lookahead", "--refine-grid", "5"], "argument --refine-grid: only with --safety-margin"),
    (["--planner", "lookahead", "--safety-margin", "0.1", "--refine-grid", "1"],
     "argument --refine-grid: must be an integer >= 2"),
    (["--policy", "policy.pt2", "--safety-margin", "0.1"], "argument --safety-margin: only with --planner lookahead"),
    ([], "one of the arguments --policy --planner is required"),
])
def test_bad_lookahead_option_is_refused_before_the_station_starts(monkeypatch, capsys, argv, named):
    from torchrl_ctfde.deploy import serve

    def never(*args, **kwargs):
        raise AssertionError("the station started")

    monkeypatch.setattr(serve, "GroundStation", never)
    monkeypatch.setattr(serve.SwarmRuntime, "load", never)
    with pytest.raises(SystemExit) as exit_:
        serve.main(argv)
    assert exit_.value.code == 2
    assert named in capsys.readouterr().err


def test_lookahead_runtime_refuses_what_it_cannot_fly():
    with pytest.raises(ValueError, match="horizon"):
        SwarmRuntime.lookahead(horizon=0)
    with pytest.raises(ValueError, match=r"actions must lie in \[0.1, 3.0\]\^3"):
        SwarmRuntime.lookahead(actions=[[0.1, 0.1, 4.0]])
    with pytest.raises(ValueError, match="a planner compiles its own"):
        SwarmRuntime(SwarmRuntime.lookahead().planner, SwarmRuntime.lookahead().config, compile=True)
    with pytest.raises(ValueError, match="UAVRuntime runs an actor"):
        UAVRuntime(SwarmRuntime.lookahead())


def test_lookahead_cli_answers_as_the_station(monkeypatch, capsys):
    from torchrl_ctfde.deploy import serve

    actions = [[0.1, 0.1, 0.1], [3.0, 3.0, 3.0], [1.55, 1.55, 1.55]]
    lines = [json.dumps({"frame": 0, "t": 0.0, "uavs": START, "targets": GOAL, "hazards": HAZARDS}), "{not json"]
    lines += [json.dumps({"frame": k, "t": 0.1 * k, "uavs": {i: [p[0] + 0.1 * k, p[1], p[2]] for i, p in START.items()}})
              for k in range(1, 6)]
    monkeypatch.setattr(sys, "stdin", io.TextIOWrapper(io.BytesIO(("\n".join(lines) + "\n").encode())))
    argv = ["--planner", "lookahead", "--horizon", "3", "--gamma", "0.9", "--actions",
            ";".join(",".join(map(str, a)) for a in actions)]
    assert serve.main(argv) == 0
    replies = [_strict(text) for text in capsys.readouterr().out.splitlines()]
    station = GroundStation(SwarmRuntime.lookahead(horizon=3, gamma=0.9, actions=actions))
    assert replies == [_strict(json.dumps(station.handle_line(line))) for line in lines]
    assert [r["ok"] for r in replies] == [True, False] + [True] * 5
    assert {r["commands"]["cf0"]["mode"] for r in replies if r["ok"]} == {"plan"}


def test_safe_lookahead_cli_flies_the_barrier_and_the_refined_grid(monkeypatch, capsys):
    from torchrl_ctfde.deploy import serve
    from torchrl_ctfde.planners import action_grid

    lines = [json.dumps({"frame": 0, "t": 0.0, "uavs": START, "targets": GOAL, "hazards": HAZARDS})]
    lines += [json.dumps({"frame": k, "t": 0.1 * k, "uavs": {i: [p[0] + 0.1 * k, p[1], p[2]] for i, p in START.items()}})
              for k in range(1, 4)]
    monkeypatch.setattr(sys, "stdin", io.TextIOWrapper(io.BytesIO(("\n".join(lines) + "\n").encode())))
    argv = ["--planner", "lookahead", "--horizon", "3", "--safety-margin", "0.2", "--safety-rate", "0.7",
            "--refine-grid", "4"]
    assert serve.main(argv) == 0
    replies = [_strict(text) for text in capsys.readouterr().out.splitlines()]
    runtime = SwarmRuntime.lookahead(horizon=3, safety_margin=0.2, safety_rate=0.7, refine_actions=action_grid(4))
    planner = runtime.planner
    assert (planner.safety_margin, planner.safety_rate, planner.refine_actions.shape[0]) == (0.2, 0.7, 64)
    station = GroundStation(runtime)
    assert replies == [_strict(json.dumps(station.handle_line(line))) for line in lines]
    assert all(r["ok"] for r in replies)


# ---------------------------------------------------------------------- property test
BAD_NUMBERS = [float("nan"), float("inf"), -float("inf"), 1e300, -1e300, 3.5e38, -1e39, HUGE, -HUGE, 1e6, -1e6]
BAD_SCALARS = [None, True, False, "1.0", "", [], {}, [[1.0, 2.0, 3.0]], {"x": 1.0}]


class Dup:
    """A JSON object written with the given (possibly repeated) key-value pairs."""

    def __init__(self, pairs):
        self.pairs = pairs


def _encode(value) -> str:
    # json.dumps with duplicate keys (Dup), NaN / Infinity literals and huge integers as they come
    if isinstance(value, Dup):
        return "{" + ", ".join(f"{json.dumps(k)}: {_encode(v)}" for k, v in value.pairs) + "}"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{json.dumps(str(k))}: {_encode(v)}" for k, v in value.items()) + "}"
    if isinstance(value, list):
        return "[" + ", ".join(_encode(v) for v in value) + "]"
    return json.dumps(value)


# every strategy is built once, here (building them inside the draws costs more than the station)
def _axis(axis, margin=0.5):
    # hypothesis's floats already favour the bounds, 0.0, -0.0 and subnormals
    return st.floats(ARENA_LOW[axis] - margin, ARENA_HIGH[axis] + margin, allow_subnormal=True)


POINT = st.one_of(st.tuples(_axis(0), _axis(1), _axis(2)).map(list),  # inside the validation box
                  st.sampled_from([[-5.5, 5.5, -0.5], [5, -5, 4], [0, 0, 0], [5e-324, -1e-40, 4.5]]).map(list))
VELOCITY = st.lists(st.floats(-5.0, 5.0), min_size=3, max_size=3)
FIX = st.one_of(POINT, st.fixed_dictionaries({"position": POINT}, optional={"velocity": st.one_of(st.none(), VELOCITY)}))
HAZARD = st.fixed_dictionaries({"position": POINT}, optional={"radius": st.floats(0.1, 1.0)})
ROSTER_ID = st.sampled_from(IDS)
AXIS = st.integers(0, 2)
GOOD_FRAME = st.fixed_dictionaries(
    {"uavs": st.dictionaries(st.sampled_from([*IDS, "x1"]), FIX, max_size=4)},
    optional={"frame": st.one_of(st.integers(-(2 ** 53), 2 ** 53), st.text(max_size=8)),
              "t": st.one_of(st.floats(-1e3, 1e3), st.integers(0, 10 ** 6)),
              "hazards": st.lists(HAZARD, max_size=2),
              "targets": st.dictionaries(st.sampled_from([*IDS, "x2"]), POINT, max_size=2),
              "starts": st.dictionaries(ROSTER_ID, POINT, max_size=2)},
)
BAD_HEADER = {  # values that "frame" and "t" must refuse (1e6 is a valid id and time, "1.0" a valid id)
    "frame": st.sampled_from(BAD_NUMBERS[:-2] + [True, False, [0.1], {"a": 1}, "x" * 65]),
    "t": st.sampled_from(BAD_NUMBERS[:-2] + [1e11, -1e11, True, "1.0", [0.1], {"a": 1}]),
}
BAD_COMPONENT = st.sampled_from(BAD_NUMBERS + BAD_SCALARS)
BAD_POINT_COMPONENT = st.sampled_from(BAD_NUMBERS + BAD_SCALARS + [40.0, -5.51])
BAD_POINT = st.sampled_from(BAD_SCALARS + [[1.0, 2.0], [1.0, 2.0, 3.0, 4.0], 1.0])
BAD_HAZARD_COMPONENT = st.sampled_from(BAD_NUMBERS + BAD_SCALARS + [-5.51, 40.0])
BAD_RADIUS = st.sampled_from(BAD_NUMBERS + [0, -0.5, 1e-4, 50.0, None, "0.5", True])
BAD_HAZARDS = st.sampled_from([{}, "none", 3, True, [1.0], [{"radius": 0.5}], [[0.0, 0.0, 2.0]]])
BAD_UAVS = st.sampled_from([[], "cf0", 1, True, [["cf0", [0.0, 0.0, 2.0]]]])
TOP_KEY = st.sampled_from(["frame", "t", "uavs", "hazards", "targets"])
NOT_OBJECT = st.sampled_from([[{"frame": 1}], 1, "frame", None, True, 1e300])
FRAME_FAULT = st.sampled_from(["frame", "t", "target", "start", "hazard", "radius", "hazards", "uavs", "dup_top",
                               "dup_target", "dup_hazard", "truncated", "not_object", "bytes"])
UAV_FAULT = st.sampled_from(["component", "whole", "velocity", "velocity_whole", "no_position", "dup_id", "dup_key"])
BAD_FIX = st.sampled_from(BAD_NUMBERS + BAD_SCALARS + [[1.0, 2.0], [1.0, 2.0, 3.0, 4.0]])
BAD_VELOCITY_COMPONENT = st.sampled_from(BAD_NUMBERS + BAD_SCALARS + [25.0])
BAD_VELOCITY = st.sampled_from([True, 1.0, "v", {}, [1.0], [[0.0] * 3]])
KEYS = st.sampled_from(["frame", "t", "uavs", "hazards", "targets", "starts", "position", "velocity", "radius", *IDS])
JSON_VALUE = st.recursive(
    st.one_of(st.none(), st.booleans(), st.integers(), st.sampled_from(BAD_NUMBERS),
              st.floats(allow_nan=True, allow_infinity=True), st.floats(-6.0, 6.0), st.text(max_size=4)),
    lambda inner: st.one_of(st.lists(inner, max_size=4), st.dictionaries(KEYS, inner, max_size=4),
                            st.lists(st.tuples(KEYS, inner), max_size=4).map(Dup)),
    max_leaves=6,
)
RANDOM_FRAME = st.fixed_dictionaries({}, optional={k: JSON_VALUE for k in ("frame", "t", "uavs", "hazards",
                                                                           "targets", "starts")})
TEXT = st.text(st.characters(blacklist_characters="\n"), min_size=1, max_size=30)
BLANK = st.sampled_from(["", " ", "\t", "  \r"])
LINE_KIND = st.sampled_from(["good", "good", "frame_fault", "uav_fault", "uav_fault", "random", "random_frame",
                             "text", "blank"])


def _frame_fault(draw, frame):
    """``frame`` with one fault that refuses it as a whole: (text, "refused")."""
    kind = draw(FRAME_FAULT)
    if kind in ("frame", "t"):
        frame[kind] = draw(BAD_HEADER[kind])
    elif kind in ("target", "start"):
        field = kind + "s"
        p = draw(POINT)
        if draw(st.booleans()):
            p[draw(AXIS)] = draw(BAD_POINT_COMPONENT)
        else:
            p = draw(BAD_POINT)
        frame[field] = {**frame.get(field, {}), draw(ROSTER_ID): p}
    elif kind in ("hazard", "radius"):
        h = draw(HAZARD)
        if kind == "hazard":
            h["position"][draw(AXIS)] = draw(BAD_HAZARD_COMPONENT)
        else:
            h["radius"] = draw(BAD_RADIUS)
        frame["hazards"] = [*frame.get("hazards", []), h]
    elif kind == "hazards":
        frame["hazards"] = draw(BAD_HAZARDS)
    elif kind == "uavs":
        frame["uavs"] = draw(BAD_UAVS)
    elif kind == "dup_top":
        key = draw(TOP_KEY)
        value = frame.get(key, {"frame": 1, "t": 0.5, "uavs": {}, "hazards": [], "targets": {}}[key])
        return _encode(Dup(list(frame.items()) + [(key, value)] * (1 if key in frame else 2))), "refused"
    elif kind == "dup_target":
        i = draw(ROSTER_ID)
        return _encode({**frame, "targets": Dup([(i, draw(POINT)), (i, draw(POINT))])}), "refused"
    elif kind == "dup_hazard":
        h = Dup([("position", draw(POINT)), ("radius", 0.5), ("radius", 0.5)])
        return _encode({**frame, "hazards": [h]}), "refused"
    elif kind == "truncated":
        text = _encode(frame)
        return text[:draw(st.integers(1, len(text) - 1))], "refused"
    elif kind == "not_object":
        return _encode(draw(NOT_OBJECT)), "refused"
    else:  # bytes that are not UTF-8
        return b"\xff" + _encode(frame).encode(), "refused"
    return _encode(frame), "refused"


def _uav_fault(draw, frame):
    """``frame`` with one fault in one roster UAV's fix: (text, ("uav", id))."""
    frame.pop("targets", None)  # the roster stays the primed one
    i = draw(ROSTER_ID)
    kind = draw(UAV_FAULT)
    uavs = frame["uavs"]
    if kind == "component":
        p = draw(POINT)
        p[draw(AXIS)] = draw(BAD_COMPONENT)
        uavs[i] = p if draw(st.booleans()) else {"position": p}
    elif kind == "whole":
        uavs[i] = draw(BAD_FIX)
        if uavs[i] == {}:
            uavs[i] = {"velocity": [0.0, 0.0, 0.0]}  # an object without a position
    elif kind == "velocity":
        v = draw(VELOCITY)
        v[draw(AXIS)] = draw(BAD_VELOCITY_COMPONENT)
        uavs[i] = {"position": draw(POINT), "velocity": v}
    elif kind == "velocity_whole":
        uavs[i] = {"position": draw(POINT), "velocity": draw(BAD_VELOCITY)}
    elif kind == "no_position":
        uavs[i] = {"velocity": draw(VELOCITY)}
    elif kind == "dup_id":
        pairs = [(k, v) for k, v in uavs.items() if k != i] + [(i, draw(POINT)), (i, draw(POINT))]
        return _encode({**frame, "uavs": Dup(pairs)}), ("uav", i)
    else:
        p = draw(POINT)
        uavs[i] = Dup([("position", p), ("position", p)])
    return _encode(frame), ("uav", i)


@st.composite
def lines(draw):
    """One input line and what it must do: "any", "refused", ("uav", id) or "blank"."""
    kind = draw(LINE_KIND)
    if kind == "good":
        return _encode(draw(GOOD_FRAME)), "any"
    if kind == "frame_fault":
        return _frame_fault(draw, draw(GOOD_FRAME))
    if kind == "uav_fault":
        return _uav_fault(draw, draw(GOOD_FRAME))
    if kind == "random":
        return _encode(draw(JSON_VALUE)), "any"
    if kind == "random_frame":
        return _encode(draw(RANDOM_FRAME)), "any"
    if kind == "text":
        text = draw(TEXT)
        return text, ("any" if text.strip() else "blank")
    return draw(BLANK), "blank"


LINES = st.lists(lines(), min_size=1, max_size=2)


@pytest.fixture(scope="module")
def primed_state(runtime):
    return copy.deepcopy(_primed(runtime).snapshot())


def _check_stream(runtime, primed_state, stream):
    station = GroundStation(runtime)
    station._restore(copy.deepcopy(primed_state))  # as after the priming frame, without deciding it again
    for line, expect in stream:
        if isinstance(line, str) and len(line) % 2 == 0:  # half the lines end in a newline, as read from a file
            line += "\n"
        before = _state(station)
        out, log = io.StringIO(), io.StringIO()
        count = station.serve([line], out, log)
        text = out.getvalue()
        assert log.getvalue() == "", log.getvalue()  # no input is an internal error
        if expect == "blank":
            assert count == 0 and text == "" and _state(station) == before
            continue
        assert count == 1 and text.endswith("\n") and text.count("\n") == 1  # one reply, on one line
        reply = _assert_reply(_strict(text))
        if expect == "any" and reply["errors"] and reply["errors"][-1].endswith("holding every UAV"):
            expect = "refused"  # a frame the station refused must have left it as it was
        if expect == "refused":
            _refused(reply, before, station)
        elif expect != "any":  # ("uav", id): that UAV holds, the rest of the frame is not refused
            i = expect[1]
            assert not reply["ok"] and any(i in e for e in reply["errors"]), reply["errors"]
            assert not reply["errors"][-1].endswith("holding every UAV"), reply["errors"]
            assert reply["commands"][i]["mode"] == "hold" and _in_arena(reply["commands"][i]["position"])
            assert _state(station)["last_fix"][i] == before["last_fix"][i]


PROPERTY = {"deadline": None, "derandomize": True,
            "suppress_health_check": [HealthCheck.too_slow, HealthCheck.data_too_large]}


@settings(max_examples=2000, **PROPERTY)
@given(stream=LINES)
def test_no_line_can_break_the_station(runtime, primed_state, stream):
    _check_stream(runtime, primed_state, stream)


@pytest.mark.slow  # python -m pytest -m slow test/test_serve.py
@settings(max_examples=20000, **PROPERTY)
@given(stream=st.lists(lines(), min_size=1, max_size=8))
def test_no_line_can_break_the_station_long(runtime, primed_state, stream):
    _check_stream(runtime, primed_state, stream)
