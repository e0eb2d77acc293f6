"""Commander: validation, scenario files, CLI (subprocesses) and Python API over real Zenoh on loopback."""
from __future__ import annotations

import dataclasses
import math
import re
import subprocess
import sys
import time

import numpy as np
import pytest

from shared.config import REPO_ROOT, load_stack_config
from shared.errors import CommandError, ConfigError
from shared.messages import Push, VelocityCommand
from shared.transport import Node

from services.commander import Commander, Scenario, load_scenario, make_push, make_velocity

CFG = load_stack_config()
LIM = CFG.commands
BODIES = tuple(CFG.motor_sim.push_bodies)
SCENARIOS = sorted((REPO_ROOT / "scenarios").glob("*.yaml"))


# --------------------------------------------------------------------------- fixtures
@pytest.fixture
def transport(base_port):
    return dataclasses.replace(CFG.transport, base_port=base_port)


@pytest.fixture
def planner_node(transport):
    """A session listening on the planner's port (as the planner would), for subscribers."""
    node = Node(transport, "planner")
    yield node
    node.close()


@pytest.fixture
def vel_box(planner_node):
    return planner_node.inbox(planner_node.topics.cmd_velocity, VelocityCommand.decode)


@pytest.fixture
def motor_node(transport):
    node = Node(transport, "motor_sim")
    yield node
    node.close()


@pytest.fixture
def push_box(motor_node):
    return motor_node.inbox(motor_node.topics.cmd_push, Push.decode)


def _cli(*argv: str, timeout: float = 30.0) -> tuple[subprocess.CompletedProcess, float]:
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, "-m", "services.commander", *argv], cwd=REPO_ROOT,
                          capture_output=True, text=True, timeout=timeout)
    return proc, time.monotonic() - t0


# --------------------------------------------------------------------------- make_velocity
RANGES = {"vx": f"[{-LIM.vx:g}, {LIM.vx:g}]", "vy": f"[{-LIM.vy:g}, {LIM.vy:g}]",
          "wz": f"[{-LIM.wz:g}, {LIM.wz:g}]", "height": f"[{LIM.height_min:g}, {LIM.height_max:g}]"}
TOO_BIG = {"vx": LIM.vx + 0.1, "vy": -(LIM.vy + 0.1), "wz": LIM.wz * 2,
           "height": LIM.height_max + 0.05}


def _vel(**kw):
    args = {"vx": 0.0, **kw}
    return make_velocity(LIM, **args)


@pytest.mark.parametrize("field", ["vx", "vy", "wz", "height"])
def test_velocity_out_of_range_rejected_naming_field_value_and_range(field):
    bad = TOO_BIG[field]
    with pytest.raises(CommandError) as e:
        _vel(**{field: bad})
    msg = str(e.value)
    assert msg.startswith(f"{field} = {bad:g}"), msg
    assert RANGES[field] in msg, msg


@pytest.mark.parametrize("field", ["vx", "vy", "wz", "height"])
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_velocity_nonfinite_rejected_naming_field(field, bad):
    with pytest.raises(CommandError, match=rf"^{field} = .*not a finite number.*allowed range"):
        _vel(**{field: bad})


@pytest.mark.parametrize("field", ["vx", "vy", "wz", "height"])
@pytest.mark.parametrize("bad", ["0.1", True, [0.1], object()])
def test_velocity_non_number_rejected_naming_field(field, bad):
    with pytest.raises(CommandError, match=rf"^{field} = .*not a number"):
        _vel(**{field: bad})


def test_velocity_limits_are_inclusive_and_one_ulp_beyond_is_rejected():
    for field, lo, hi in (("vx", -LIM.vx, LIM.vx), ("vy", -LIM.vy, LIM.vy), ("wz", -LIM.wz, LIM.wz),
                          ("height", LIM.height_min, LIM.height_max)):
        for edge in (lo, hi):
            assert getattr(_vel(**{field: edge}), field) == edge
        with pytest.raises(CommandError, match=field):
            _vel(**{field: float(np.nextafter(hi, math.inf))})
        with pytest.raises(CommandError, match=field):
            _vel(**{field: float(np.nextafter(lo, -math.inf))})


def test_velocity_height_none_is_default_and_values_are_not_clamped():
    c = make_velocity(LIM, 0.25, -0.1, 0.5, t_apply_ns=7, seq=3, t_ns=9)
    assert (c.vx, c.vy, c.wz, c.height) == (0.25, -0.1, 0.5, LIM.default_height)
    assert (c.t_apply_ns, c.seq, c.t_ns) == (7, 3, 9)
    back = VelocityCommand.decode(c.encode())
    assert (back.vx, back.vy, back.wz, back.height, back.t_apply_ns) == (0.25, -0.1, 0.5,
                                                                         LIM.default_height, 7)
    assert make_velocity(LIM, np.float32(0.5)).vx == 0.5       # numpy scalars are numbers


@pytest.mark.parametrize("field", ["t_apply_ns", "seq", "t_ns"])
def test_velocity_negative_or_float_counters_rejected(field):
    for bad in (-1, 1.5):
        with pytest.raises(CommandError, match=field):
            make_velocity(LIM, 0.0, **{field: bad})


# --------------------------------------------------------------------------- make_push
def test_push_unknown_body_rejected_listing_valid_bodies():
    with pytest.raises(CommandError) as e:
        make_push(LIM, BODIES, "nope", (0.0, 10.0, 0.0))
    msg = str(e.value)
    assert "'nope'" in msg and all(b in msg for b in BODIES), msg


def test_push_force_and_torque_limits_are_on_the_norm_and_inclusive():
    f = LIM.push_force / math.sqrt(2.0)
    ok = make_push(LIM, BODIES, "base", (f, f, 0.0))              # norm == limit (to rounding)
    assert np.allclose(ok.force, (f, f, 0.0)) and np.all(ok.torque == 0.0)
    c = 0.8 * LIM.push_force                                     # each component within, norm beyond
    with pytest.raises(CommandError, match=r"^force = .*norm .* out of range"):
        make_push(LIM, BODIES, "base", (c, c, 0.0))
    make_push(LIM, BODIES, "base", (0, 0, 0), torque=(0.0, 0.0, LIM.push_torque))
    with pytest.raises(CommandError, match=r"^torque = .*norm"):
        make_push(LIM, BODIES, "base", (0, 0, 0), torque=(0.0, 0.0, LIM.push_torque + 1e-9))


@pytest.mark.parametrize("field", ["force", "torque"])
@pytest.mark.parametrize("bad", [(0.0, math.nan, 0.0), (math.inf, 0.0, 0.0), (0.0, 1.0),
                                 (1.0, 2.0, 3.0, 4.0), "abc", 5.0, (0.0, "1", 0.0)])
def test_push_bad_vectors_rejected_naming_field(field, bad):
    kw = {"force": (0.0, 1.0, 0.0), "torque": (0.0, 0.0, 0.0), field: bad}
    with pytest.raises(CommandError, match=rf"^{field}"):
        make_push(LIM, BODIES, "base", kw["force"], kw["torque"])


@pytest.mark.parametrize("bad", [0.0, -0.1, LIM.push_duration + 1e-6, math.nan, math.inf, "0.1"])
def test_push_duration_rejected_outside_open_closed_interval(bad):
    with pytest.raises(CommandError, match=r"^duration = .*\(0, "):
        make_push(LIM, BODIES, "base", (0.0, 1.0, 0.0), duration=bad)


def test_push_valid_roundtrips_and_duration_limit_inclusive():
    p = make_push(LIM, BODIES, "left_foot", [1.0, 2.0, 3.0], np.array([0.1, 0.2, 0.3]),
                  duration=LIM.push_duration, t_apply_ns=5, seq=2)
    back = Push.decode(p.encode())
    assert back.body == "left_foot" and back.duration_s == LIM.push_duration
    assert np.array_equal(back.force, [1.0, 2.0, 3.0]) and np.array_equal(back.torque, [0.1, 0.2, 0.3])
    assert (back.t_apply_ns, back.seq) == (5, 2)


# --------------------------------------------------------------------------- scenario files
def test_the_required_scenarios_exist():
    names = {p.stem for p in SCENARIOS}
    assert {"stand", "demo", "walk_forward", "push_lateral", "stand_push"} <= names


@pytest.mark.parametrize("path", SCENARIOS, ids=lambda p: p.name)
def test_every_scenario_file_loads(path):
    sc = load_scenario(path, LIM, BODIES)
    assert isinstance(sc, Scenario) and sc.name == path.stem and sc.description
    assert sc.events and isinstance(sc.events[0][1], VelocityCommand)
    times = [t for t, _ in sc.events]
    assert times == sorted(times) and all(0.0 <= t <= sc.duration_s for t in times)
    for t, msg in sc.events:
        assert msg.t_apply_ns == round(t * 1e9)
        type(msg).decode(msg.encode())                           # wire-valid


def test_scenario_contents_match_their_descriptions():
    def load(n):
        return load_scenario(REPO_ROOT / "scenarios" / f"{n}.yaml", LIM, BODIES)

    stand = load("stand")
    assert stand.duration_s == 10.0 and len(stand.events) == 1
    v = stand.events[0][1]
    assert (v.vx, v.vy, v.wz) == (0.0, 0.0, 0.0)
    walk = load("walk_forward")
    assert walk.duration_s == 6.0 and walk.events[0][1].vx == 0.5
    for name, dur, at, fy in (("demo", 5.0, 2.0, 20.0), ("stand_push", 4.0, 1.0, 40.0), ("push_lateral", 3.5, 1.83, 100.0)):
        sc = load(name)
        pushes = [(t, m) for t, m in sc.events if isinstance(m, Push)]
        assert sc.duration_s == dur and len(pushes) == 1
        t, p = pushes[0]
        assert t == at and p.body == "base" and p.duration_s == 0.1
        assert np.array_equal(p.force, [0.0, fy, 0.0])


_HEAD = "name: bad\ndescription: broken\nduration_s: 5.0\n"
_VEL = "    velocity: {vx: 0.0, vy: 0.0, wz: 0.0}\n"
MALFORMED = {
    # case: (text, line, key path, words in the message)
    "unknown_top_key": (_HEAD + "events: []\nspeed: 3\n", 5, "speed", "unknown key"),
    "unknown_event_key": (_HEAD + "events:\n  - at: 0.0\n    when: 1\n" + _VEL, 6,
                          "events[0].when", "unknown key"),
    "unknown_velocity_key": (_HEAD + "events:\n  - at: 0.0\n    velocity:\n      vx: 0.0\n"
                             "      vy: 0.0\n      wz: 0.0\n      vz: 1.0\n", 10,
                             "events[0].velocity.vz", "unknown key"),
    "missing_top_key": ("name: bad\ndescription: broken\nevents: []\n", 1, "duration_s", "missing"),
    "missing_velocity_key": (_HEAD + "events:\n  - at: 0.0\n    velocity: {vx: 0.0, wz: 0.0}\n",
                             6, "vy", "missing"),
    "missing_push_key": (_HEAD + "events:\n  - at: 1.0\n    push: {body: base, force: [0, 1, 0]}\n",
                         6, "duration", "missing"),
    "bad_type_duration": ("name: bad\ndescription: x\nduration_s: long\nevents: []\n", 3,
                          "duration_s", "expected a finite number"),
    "bad_type_vx": (_HEAD + "events:\n  - at: 0.0\n    velocity:\n      vx: fast\n"
                    "      vy: 0.0\n      wz: 0.0\n", 7, "events[0].velocity.vx", "expected"),
    "bad_type_force": (_HEAD + "events:\n  - at: 1.0\n    push:\n      body: base\n"
                       "      force: 40\n      duration: 0.1\n", 8, "events[0].push.force",
                       "expected a list"),
    "bad_type_events": (_HEAD + "events: {at: 1}\n", 4, "events", "expected a list"),
    "out_of_order": (_HEAD + "events:\n  - at: 2.0\n" + _VEL + "  - at: 1.0\n" + _VEL, 7,
                     "events[1].at", "non-decreasing"),
    "at_beyond_duration": (_HEAD + "events:\n  - at: 5.5\n" + _VEL, 5, "events[0].at", "outside"),
    "unknown_body": (_HEAD + "events:\n  - at: 1.0\n    push:\n      body: torso\n"
                     "      force: [0.0, 40.0, 0.0]\n      duration: 0.1\n", 7,
                     "events[0].push.body", "valid bodies: " + ", ".join(BODIES)),
    "both_velocity_and_push": (_HEAD + "events:\n  - at: 1.0\n" + _VEL +
                               "    push: {body: base, force: [0, 1, 0], duration: 0.1}\n", 7,
                               "events[0]", "both velocity and push"),
    "neither_velocity_nor_push": (_HEAD + "events:\n  - at: 1.0\n", 5, "events[0]",
                                  "exactly one"),
    "out_of_range_vx": (_HEAD + "events:\n  - at: 0.0\n    velocity:\n      vx: 9.0\n"
                        "      vy: 0.0\n      wz: 0.0\n", 7, "events[0].velocity.vx",
                        "out of range"),
    "push_force_too_big": (_HEAD + "events:\n  - at: 1.0\n    push:\n      body: base\n"
                           "      force: [0.0, 1000.0, 0.0]\n      duration: 0.1\n", 8,
                           "events[0].push.force", "out of range"),
    "nan_height": (_HEAD + "events:\n  - at: 0.0\n    velocity:\n      vx: 0.0\n      vy: 0.0\n"
                   "      wz: 0.0\n      height: .nan\n", 10, "events[0].velocity.height",
                   "finite"),
}


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_malformed_scenario_gives_config_error_with_file_line_and_key(case, tmp_path):
    text, line, key, words = MALFORMED[case]
    path = tmp_path / f"{case}.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError) as e:
        load_scenario(path, LIM, BODIES)
    msg = str(e.value)
    assert msg.startswith(f"{path}:{line}: "), msg
    assert key in msg and words in msg, msg


def test_optional_height_and_torque_are_used_when_given(tmp_path):
    path = tmp_path / "opt.yaml"
    path.write_text(_HEAD + "events:\n  - at: 0.5\n    velocity: {vx: 0.1, vy: 0.0, wz: 0.0, "
                    "height: 0.5}\n  - at: 0.5\n    push: {body: base, force: [1, 0, 0], "
                    "torque: [0, 0, 2], duration: 0.2}\n")
    sc = load_scenario(path, LIM, BODIES)
    (t0, v), (t1, p) = sc.events
    assert t0 == t1 == 0.5 and v.height == 0.5 and v.t_apply_ns == 500_000_000
    assert np.array_equal(p.torque, [0.0, 0.0, 2.0]) and p.duration_s == 0.2


def test_missing_scenario_file_is_config_error(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_scenario(tmp_path / "nope.yaml", LIM, BODIES)


# --------------------------------------------------------------------------- CLI (subprocesses)
@pytest.mark.parametrize("argv, field", [
    (["vel", "--vx", "nan"], "vx"),
    (["vel", "--vx", "99"], "vx"),
    (["vel", "--vx", "0.1", "--height", "inf"], "height"),
    (["push", "--body", "nope", "--force", "0", "10", "0", "--duration", "0.1"], "body"),
    (["push", "--body", "base", "--force", "0", "nan", "0", "--duration", "0.1"], "force"),
], ids=["vx_nan", "vx_99", "height_inf", "push_unknown_body", "push_force_nan"])
def test_cli_bad_input_exits_2_with_message_and_sends_nothing(argv, field, base_port, vel_box,
                                                              push_box):
    proc, _ = _cli("cmd", *argv, "--base-port", str(base_port), "--timeout", "5")
    assert proc.returncode == 2, proc
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and re.search(rf"error: {field}(\[\d\])? = ", lines[0]), proc.stderr
    assert proc.stdout == ""
    assert vel_box.get(timeout=1.0) is None
    assert push_box.get(timeout=0.01) is None


def test_cli_valid_velocity_is_received_and_decodes(base_port, vel_box):
    proc, _ = _cli("cmd", "vel", "--vx", "0.2", "--base-port", str(base_port), "--timeout", "10")
    assert proc.returncode == 0, proc.stderr
    assert "vx=0.2" in proc.stdout and "cmd/velocity" in proc.stdout
    msg = vel_box.get(timeout=5.0)
    assert isinstance(msg, VelocityCommand)
    assert (msg.vx, msg.vy, msg.wz, msg.height, msg.t_apply_ns) == (0.2, 0.0, 0.0,
                                                                     LIM.default_height, 0)


def test_cli_valid_push_is_received_and_decodes(base_port, push_box):
    proc, _ = _cli("cmd", "push", "--body", "base", "--force", "0", "40", "0", "--torque", "0", "0",
                   "1", "--duration", "0.1", "--base-port", str(base_port), "--timeout", "10")
    assert proc.returncode == 0, proc.stderr
    msg = push_box.get(timeout=5.0)
    assert isinstance(msg, Push) and msg.body == "base" and msg.duration_s == 0.1
    assert np.array_equal(msg.force, [0.0, 40.0, 0.0]) and np.array_equal(msg.torque, [0, 0, 1])


def test_cli_no_subscriber_exits_1_within_timeout(base_port):
    proc, elapsed = _cli("cmd", "vel", "--vx", "0.2", "--base-port", str(base_port),
                         "--timeout", "1")
    assert proc.returncode == 1, proc
    assert "no stack running (nothing listens on 127.0.0.1:" in proc.stderr, proc.stderr
    # waited the timeout, then gave up: 1 s + interpreter start-up and session opening
    assert 1.0 <= elapsed < 8.0, elapsed


# --------------------------------------------------------------------------- Python API
def test_api_velocity_delivered_and_decoded_equal(base_port, vel_box):
    with Commander(base_port=base_port, connect_timeout=10.0) as c:
        sent = c.velocity(0.3, -0.1, 0.4, height=0.55, t_apply_s=1.5)
        sent2 = c.velocity(0.0)
    got, got2 = vel_box.get(timeout=5.0), vel_box.get(timeout=5.0)
    for a, b in ((sent, got), (sent2, got2)):
        assert b is not None
        assert (a.seq, a.t_ns, a.t_apply_ns, a.vx, a.vy, a.wz, a.height) == \
               (b.seq, b.t_ns, b.t_apply_ns, b.vx, b.vy, b.wz, b.height)
    assert (got.vx, got.vy, got.wz, got.height, got.t_apply_ns) == (0.3, -0.1, 0.4, 0.55,
                                                                     1_500_000_000)
    assert got2.seq == got.seq + 1 and got.t_ns > 0


def test_api_push_delivered_and_decoded_equal(base_port, push_box):
    with Commander(base_port=base_port, connect_timeout=10.0) as c:
        sent = c.push("right_lower_arm", (1.0, 2.0, 3.0), torque=(0.1, 0.0, -0.2), duration=0.25,
                      t_apply_s=0.5)
    got = push_box.get(timeout=5.0)
    assert got is not None
    assert (got.seq, got.t_ns, got.t_apply_ns, got.body, got.duration_s) == \
           (sent.seq, sent.t_ns, 500_000_000, "right_lower_arm", 0.25)
    assert np.array_equal(got.force, sent.force) and np.array_equal(got.torque, [0.1, 0.0, -0.2])


def test_api_invalid_input_raises_and_sends_nothing(base_port, vel_box, push_box):
    with Commander(base_port=base_port, connect_timeout=10.0) as c:
        with pytest.raises(CommandError, match="vx"):
            c.velocity(math.nan)
        with pytest.raises(CommandError, match="t_apply_s"):
            c.velocity(0.1, t_apply_s=-1.0)
        with pytest.raises(CommandError, match="body"):
            c.push("nope", (0.0, 1.0, 0.0))
        with pytest.raises(CommandError, match="points\\[1\\]"):
            c.profile([(0.0, 0.0, 0.0, 0.0), (0.1, 99.0, 0.0, 0.0)])
        assert vel_box.get(timeout=1.0) is None and push_box.get(timeout=0.01) is None
        ok = c.velocity(0.1)                                      # a rejected command takes no seq
    assert ok.seq == 0 and vel_box.get(timeout=5.0).seq == 0


def test_api_no_subscriber_raises_command_error_saying_what_is_wrong(base_port):
    with Commander(base_port=base_port, connect_timeout=0.5) as c:
        t0 = time.monotonic()
        with pytest.raises(CommandError, match=r"no stack running \(nothing listens on 127\.0\.0\.1:"):
            c.velocity(0.1)
        assert time.monotonic() - t0 < 3.0
    # a stack session that listens but has not subscribed: the planner is named
    listener = Node(dataclasses.replace(CFG.transport, base_port=base_port), "planner")
    try:
        with Commander(base_port=base_port, connect_timeout=2.0) as c:
            with pytest.raises(CommandError, match=r"no subscriber on \S+/cmd/velocity: the planner "
                                                   r"is not subscribed"):
                c.velocity(0.1)
            with pytest.raises(CommandError, match=r"no subscriber on \S+/cmd/push: motor_sim is not"):
                c.push("base", (0.0, 1.0, 0.0))
    finally:
        listener.close()


def test_api_profile_interpolates_and_runs_in_real_time(base_port, vel_box):
    with Commander(base_port=base_port, connect_timeout=10.0) as c:
        t0 = time.monotonic()
        sent = c.profile([(0.0, 0.0, 0.0, 0.0), (0.2, 0.2, 0.0, 0.4), (0.2, 0.0, 0.0, 0.0)],
                         period=0.05)
        elapsed = time.monotonic() - t0
    got = [vel_box.get(timeout=5.0) for _ in sent]
    assert vel_box.get(timeout=0.2) is None
    assert [round(m.vx, 9) for m in got] == [0.0, 0.05, 0.1, 0.15, 0.0]   # step at t = 0.2 wins
    assert [round(m.wz, 9) for m in got] == [0.0, 0.1, 0.2, 0.3, 0.0]
    assert [m.seq for m in got] == list(range(5))
    assert 0.2 <= elapsed < 1.0, elapsed
    span = (got[-1].t_ns - got[0].t_ns) / 1e9                   # absolute deadlines: no drift
    assert 0.19 <= span < 0.5, span


def test_example_script_is_short_and_uses_the_api():
    text = (REPO_ROOT / "examples" / "velocity_script.py").read_text()
    assert len(text.splitlines()) < 40
    assert "Commander" in text and ".profile(" in text
    compile(text, "velocity_script.py", "exec")
