"""The recording's blueprint read back: its views, and every view's entities holding data over the run.

(1) A walk with a push (``scenarios/walk_push.yaml``) run by the Zenoh stack in lockstep, recorded
by the recorder process at its default level; the blueprint store of the .rrd is read back with
``rerun.chunk.RrdReader`` and every view's content expressions are resolved against the recorded
entities: each must exist and hold data from the start to the end of the run; the commands are
held as steps (every sample is the command in force then, up to the last state).
(2) Episodes after a reset follow each other on the timeline (the writer, real MuJoCo states).
(3) The pure parts (``services/recorder/derived.py``).
"""
from __future__ import annotations

import dataclasses
import os
import signal
from pathlib import Path

import numpy as np
import pytest
import rerun.chunk as rrc

from services.commander.profiles import load_scenario
from services.recorder import blueprint as bp
from services.recorder.derived import (ContactSchedule, DiagRates, EpisodeClock, HeldCommand, PlanRate,
                                       log10_residuals, margins_by_unit)
from services.recorder.writer import RecordingWriter, open_recording
from shared.config import load_stack_config
from shared.messages import Control, Diag
from shared.robot.layout import CONTACTS

from test_recorder import column, make_plan, read_rrd, standing_states

REPO = Path(__file__).resolve().parent.parent
SCENARIO = REPO / "scenarios" / "walk_push.yaml"
DURATION = 4.0          # the push at 2.0 s and the turn from 2.5 s are in it


# ----------------------------------------------------------------------------- reading the blueprint
def read_blueprint(path: Path) -> tuple[dict[str, dict], dict[str, dict]]:
    """(views, containers) of the .rrd's blueprint: {entity path: {component: last value}}; a view's
    ``contents`` is its list of query expressions, ``tracking`` its 3D eye's tracked entity."""
    reader = rrc.RrdReader(path)
    (store,) = reader.blueprints()
    comps: dict[str, dict] = {}
    for ch in reader.store(store=store).stream():
        rb = ch.to_record_batch()
        for name in rb.schema.names:
            if ":" in name:
                vals = [v for v in rb.column(name).to_pylist() if v is not None]
                if vals:
                    comps.setdefault(ch.entity_path, {})[name] = vals[-1]
    views, containers = {}, {}
    for path, c in comps.items():
        if path.startswith("/view/") and path.count("/") == 2:
            views[path] = {"class": c["ViewBlueprint:class_identifier"][0],
                           "name": c["ViewBlueprint:display_name"][0],
                           "origin": c["ViewBlueprint:space_origin"][0],
                           "contents": comps.get(f"{path}/ViewContents", {}).get("ViewContents:query", []),
                           "tracking": comps.get(f"{path}/EyeControls3D", {}).get(
                               "EyeControls3D:tracking_entity", [None])[0]}
        elif path.startswith("/container/"):
            containers[path] = c
    return views, containers


def resolve(expressions: list[str], origin: str, entities) -> set[str]:
    """The entities a view's content expressions select (``+``/``-`` rules, ``/**`` subtrees)."""
    chosen: set[str] = set()
    for expr in expressions:
        expr = expr.strip()
        minus = expr.startswith("-")
        expr = expr.lstrip("+-").strip().replace("$origin", origin.rstrip("/"))
        if expr.endswith("/**"):
            root = expr[:-3] or "/"
            hit = {e for e in entities if e == root or e.startswith(root.rstrip("/") + "/")}
        else:
            hit = {expr} & set(entities)
        chosen = chosen - hit if minus else chosen | hit
    return chosen


# ----------------------------------------------------------------------------- (1) a walk with a push
@pytest.fixture(scope="module")
def walk(tmp_path_factory):
    """The recording of a lockstep Zenoh run of the walk-with-a-push scenario (4 s)."""
    from conftest import free_base_port
    from wbmpc.run import run_scenario
    tmp = tmp_path_factory.mktemp("walk")
    run_dir = tmp / "run"
    (run_dir / "logs").mkdir(parents=True)
    cfg = load_stack_config(mode="lockstep", seed=3)
    cfg = dataclasses.replace(cfg, transport=dataclasses.replace(cfg.transport, base_port=free_base_port()))
    scen = load_scenario(str(SCENARIO), cfg.commands, cfg.motor_sim.push_bodies)
    rrd = tmp / "walk.rrd"
    try:
        summary, _ = run_scenario(cfg, scen.events, DURATION, "zenoh", run_dir, rrd, None)
    finally:                                   # safety net: a supervisord left by a failed run
        pidf = run_dir / "supervisord.pid"
        if pidf.exists():
            try:
                os.kill(int(pidf.read_text()), signal.SIGTERM)
            except (ProcessLookupError, ValueError):
                pass
    assert not summary["fell"], summary
    return rrd, scen, read_rrd(rrd)


EVENT_VIEWS = ("TextLog",)
TABS = 1                          #: ContainerKind.Tabs        #: views of events: their entities need data, not data all along


@pytest.mark.slow
@pytest.mark.lockstep_stack           # its recording comes from a lockstep Zenoh run
def test_every_view_of_the_blueprint_shows_entities_that_hold_data_over_the_run(walk):
    check_views(*walk)


def check_views(rrd: Path, scen, ents: dict) -> None:
    views, containers = read_blueprint(rrd)
    names = {v["name"]: v for v in views.values()}
    # the layout: the views a roboticist reads, on one screen (no tab bar that scrolls)
    for want in ("robot and plan (the camera follows the base)", "vx [m/s]", "vy [m/s]", "wz [rad/s]",
                 "height [m]", "contact schedule, episode, interpolator mode, knot spacing, up/fell",
                 "swing phase (0 lift-off, 1 touch-down)", "L knee", "R ankle", "tick vs period [ms]",
                 "plan rate [Hz]", "RT factor", "problems [1/s]", "force margin [N]", "torque margin [N m]",
                 "residuals [log10]", "CPU [cores]", "counters [1/s]", "events"):
        assert want in names, (want, sorted(names))
    assert names["robot and plan (the camera follows the base)"]["tracking"] == bp.BASE
    tabs = [c for c in containers.values() if c["ContainerBlueprint:container_kind"] == [TABS]]
    assert tabs and all(len(c["ContainerBlueprint:contents"]) <= 6 for c in tabs)

    t_states = ents[bp.STATE["height"]]["t"]
    t0, t1 = t_states[0], t_states[-1]
    assert (t1 - t0) * 1e-9 > DURATION - 0.1
    early, late = t0 + 0.35 * (t1 - t0), t0 + 0.65 * (t1 - t0)
    timed = {e for e, d in ents.items() if d["t"]}
    for path, v in views.items():
        chosen = resolve(v["contents"], v["origin"], ents)
        with_data = chosen & timed
        if v["contents"] == [bp.MARGINS["cbf"]] and not load_stack_config().planner.nmpc.cbf:
            assert not with_data, with_data     # the CBF margin exists only with the CBF (off here)
            continue
        assert with_data, f"view {v['name']!r}: no entity with data among {v['contents']}"
        if v["class"] in EVENT_VIEWS or v["class"] == "StateTimeline":     # lanes: checked below
            continue
        if v["class"] == "3D":
            with_data = {bp.BASE, "/plan/torso", "/plan/forces", "/robot/torso/trajectory"}
        for e in sorted(with_data):
            t = ents[e]["t"]
            assert t[0] <= early and t[-1] >= late and len(t) >= 3, \
                f"view {v['name']!r}: {e} holds data only from {t[0] * 1e-9:.2f} to {t[-1] * 1e-9:.2f} s " \
                f"({len(t)} rows) of a run from {t0 * 1e-9:.2f} to {t1 * 1e-9:.2f} s"
        if v["class"] == "TimeSeries":
            empty = chosen - timed - {p for p in chosen if ents[p]["static"] and not ents[p]["t"]}
            assert not empty, (v["name"], empty)
    for path in (*bp.CONTACT.values(), *bp.MODES.values()):       # lanes: each state from the start
        assert ents[path]["t"] and ents[path]["t"][0] <= early, path

    # commands: held as steps over the whole run, each sample the command in force at its time
    book = [(t_s, ev) for t_s, ev in scen.events if ev.KIND == "cmd_velocity"]
    for k in ("vx", "vy", "wz", "height"):
        path = bp.COMMAND[k]
        t = ents[path]["t"]
        vals = [row[0] for row in column(ents[path], "Scalars:scalars")]
        # up to the last state (a command scheduled after the end of the run is logged when it applies)
        assert t1 in t and len(t) >= DURATION / 0.25 * 0.8, (k, len(t))
        for ti, x in zip(t, vals):
            in_force = [getattr(ev, k) for t_s, ev in book if ev.t_apply_ns <= ti]
            assert in_force and x == pytest.approx(in_force[-1]), (k, ti * 1e-9, x)
        assert len(set(vals)) == len({getattr(ev, k) for _, ev in book}), k    # every step is there
    # the contact schedule has both feet swinging, and the swing phase ramps from 0 to 1
    for foot in bp.CONTACT:
        states = [s[0] for s in column(ents[bp.CONTACT[foot]], "StateChange:state")]
        assert "swing" in states and "stance" in states, (foot, states)
    phase = np.array(column(ents[bp.SWING_PHASE], "Scalars:scalars"))
    assert phase.shape[1] == 2 and phase.max() > 0.8 and phase.min() == 0.0
    # the measured forward velocity follows the walking command (heading frame, as the command)
    vx = np.array([r[0] for r in column(ents[bp.STATE["vx"]], "Scalars:scalars")])
    tv = np.array(ents[bp.STATE["vx"]]["t"]) * 1e-9
    assert 0.2 < vx[(tv > 1.5) & (tv < 2.0)].mean() < 0.6


# ----------------------------------------------------------------------------- (2) episodes
def test_episodes_after_a_reset_follow_each_other_on_the_timeline(tmp_path):
    """Episode 2's clock restarts at 0; its rows come after episode 1's on sim_time, a plan of episode 1
    that arrives after the reset stays in episode 1, the trail starts over, the lanes name the episodes."""
    cfg = load_stack_config()
    ep1 = standing_states(100, t0_ns=2_000_000_000)           # 2.001 .. 2.100 s
    ep2 = standing_states(100, t0_ns=0)                       # 0.001 .. 0.100 s after the reset
    path = tmp_path / "episodes.rrd"
    w = RecordingWriter(open_recording(rrd=path), cfg.recorder, level=cfg.recorder.full)
    for s in ep1:
        w.write(s)
    w.write(Control(seq=1, t_ns=ep1[-1].t_ns, action="reset", duration_s=0.0))
    w.write(ep2[0])
    late = make_plan(ep1[-10], seq=5)                         # solved before the reset, arrives after it
    w.write(late)
    w.write(Diag(seq=1, t_ns=ep2[0].t_ns, service="motor_sim", values={"ticks": 3}))
    for s in ep2[1:]:
        w.write(s)
    w.close()
    ents = read_rrd(path)
    t = ents[bp.STATE["height"]]["t"]
    assert t == sorted(t) and len(t) == 200
    end1 = ep1[-1].t_ns
    assert t[99] == end1 and t[100] > end1
    offset = t[100] - ep2[0].t_ns
    assert t[-1] == offset + ep2[-1].t_ns                       # episode 2 at its own clock + offset
    assert ents["/plan/torso"]["t"] == [late.t_ns]              # in episode 1, where it was solved
    assert ents["/diag/motor_sim"]["t"] == [offset + ep2[0].t_ns]
    assert ents["/control"]["t"] == [end1]
    lanes = [s[0] for s in column(ents[bp.MODES["episode"]], "StateChange:state")]
    assert lanes == ["episode 1", "episode 2"]
    assert ents[bp.EVENTS["episode"]]["t"] == [t[100]]
    # the torso trail logged in episode 2 holds episode 2's positions only
    strips = column(ents["/robot/torso/trajectory"], "LineStrips3D:strips")
    t_strip = ents["/robot/torso/trajectory"]["t"]
    last = np.array(strips[-1][0])
    assert t_strip[-1] > end1 and len(last) <= 6              # 0.1 s at one point per 0.02 s


# ----------------------------------------------------------------------------- (3) pure parts
def test_episode_clock_tells_a_reset_from_a_late_message():
    c = EpisodeClock(late_ns=500_000_000, gap_ns=1_000_000)
    assert c.state(1_000) == (1_000, False)
    assert c.state(5_000_000_000) == (5_000_000_000, False)
    assert c.other(4_900_000_000) == 4_900_000_000
    assert c.other(5_010_000_000) == 5_010_000_000             # newer than the last logged state
    t, new = c.state(0)                                        # the clock restarted: episode 2
    assert new and c.episode == 2 and t == 5_011_000_000       # after episode 1's newest message
    assert c.other(4_900_000_000) == 4_900_000_000             # late, from episode 1
    assert c.other(300_000_000) == 5_311_000_000               # episode 2's own
    assert c.state(800_000_000)[0] == 5_811_000_000
    assert c.other(1_000_000_000) == 6_011_000_000             # ahead of episode 2 but < late: ep. 2


def test_held_command_repeats_the_command_in_force():
    h = HeldCommand(repeat_s=0.25)
    assert h.due(0) is None and h.at(0) is None
    h.add(2_000_000_000, (0.5, 0.0, 0.0, 0.6))                 # known early (a scenario), applies later
    h.add(100, (0.3, 0.0, 0.1, 0.6))
    assert h.due(200) is None                                  # logged at 100 by the writer
    assert h.due(250_000_100) == (0.3, 0.0, 0.1, 0.6)
    h.add(1_000_000_000, (0.0, 0.0, 0.0, 0.6))                 # applies later: the repeats go on
    assert h.at(999_999_999) == (0.3, 0.0, 0.1, 0.6) and h.at(1_000_000_000)[0] == 0.0
    assert h.due(500_000_200) == (0.3, 0.0, 0.1, 0.6)
    assert h.due(1_000_000_000)[0] == 0.0
    h.add(1_100_000_000, (0.1, 0.0, 0.0, 0.6))                 # applies now: logged by the writer
    assert h.due(1_200_000_000) is None and h.due(1_350_000_000)[0] == 0.1
    assert h.due(2_100_000_000)[0] == 0.5                       # the early one, in force at last


def test_contact_schedule_stitches_plans_and_ramps_the_swing_phase():
    il, ih = CONTACTS.index("left_toe"), CONTACTS.index("left_heel")
    k = 8
    knots = np.arange(k + 1) * 0.1
    c1 = np.ones((k, 4))
    c1[2:5, [il, ih]] = 0                                       # left swings from 0.2 to 0.5 s
    s = ContactSchedule()
    assert s.plan(0, knots, c1) == ([], [])
    c2 = np.ones((k, 4))
    c2[:2, [il, ih]] = 0                                        # the next plan at 0.3 s: swing to 0.5 s
    changes, phases = s.plan(300_000_000, knots, c2)            # settles the first plan up to 0.3 s
    assert [(t, f, st) for t, f, st in changes] == [(0, "left_foot", "stance"), (0, "right_foot", "stance"),
                                                   (200_000_000, "left_foot", "swing")]
    assert [t for t, _ in phases] == [0, 100_000_000, 200_000_000]
    assert phases[-1][1] == [0.0, 0.0]                          # lift-off: phase 0
    changes, phases = s.finish(600_000_000)
    assert changes == [(500_000_000, "left_foot", "stance")]
    np.testing.assert_allclose([p[1][0] for p in phases], [1 / 3, 2 / 3, 0.0])
    c3 = np.ones((k, 4))
    c3[:, [ih]] = 0
    s2 = ContactSchedule()
    s2.plan(0, knots, c3)
    assert s2.finish(10)[0] == [(0, "left_foot", "toe"), (0, "right_foot", "stance")]


def test_plan_rate_diag_rates_margins_and_residuals():
    r = PlanRate()
    assert r.update(0, 10) is None
    hz, ms = r.update(200_000_000, 30)
    assert hz == pytest.approx(100.0) and ms == pytest.approx(10.0)
    assert r.update(100_000_000, 40) is None                    # time went back
    d = DiagRates()
    assert d.update("planner", 0, {"overruns": 5, "rate_hz": 99.0, "episode": 1, "fell": False}) == {}
    got = d.update("planner", 500_000_000, {"overruns": 15, "rate_hz": 98.0, "episode": 2, "fell": True})
    assert got == {"overruns": pytest.approx(20.0)}             # floats, gauges and booleans have none
    assert d.update("planner", 1_000_000_000, {"overruns": 2}) == {}    # a restarted service
    assert margins_by_unit({"friction": 1.0, "normal_force": 2.0, "torque": 3.0, "collision": 0.1,
                            "joint_position": 0.2, "joint_velocity": 4.0, "new": 5.0}) == {
        "force": {"friction": 1.0, "normal_force": 2.0}, "torque": {"torque": 3.0},
        "distance": {"collision": 0.1}, "joint_position": {"joint_position": 0.2},
        "joint_velocity": {"joint_velocity": 4.0}, "other": {"new": 5.0}}
    assert log10_residuals({"primal": 1e-3, "dual": 100.0, "alpha": 0.5, "violation": -1.0}) == {
        "primal": pytest.approx(-3.0), "dual": pytest.approx(2.0)}


def test_the_planner_lane_shows_each_plans_knot_spacing(tmp_path):
    """The fine NMPC's plans (33 knots over 0.8 s) and the coarse one's (17) on the planner lane, a
    change of spacing logged where it happens and only then; a static planner's plans as such."""
    cfg = load_stack_config()
    states = standing_states(60)
    path = tmp_path / "spacing.rrd"
    w = RecordingWriter(open_recording(rrd=path), cfg.recorder, level=cfg.recorder.full)
    for i, s in enumerate(states):
        w.write(s)
        if i % 10 == 0:
            p = make_plan(s, seq=i, k=17 if 20 <= i < 40 else 33, dt=0.05 if 20 <= i < 40 else 0.025)
            w.write(dataclasses.replace(p, mode="nmpc"))
    w.close()
    ents = read_rrd(path)
    lane = [s[0] for s in column(ents[bp.MODES["planner"]], "StateChange:state")]
    assert lane == ["dt 25 ms", "dt 50 ms", "dt 25 ms"]
    assert ents[bp.MODES["planner"]]["t"] == [states[0].t_ns, states[20].t_ns, states[40].t_ns]
    path = tmp_path / "static.rrd"
    w = RecordingWriter(open_recording(rrd=path), cfg.recorder, level=cfg.recorder.full)
    w.write(states[0])
    w.write(make_plan(states[0]))
    w.close()
    assert [s[0] for s in column(read_rrd(path)[bp.MODES["planner"]], "StateChange:state")] == ["static"]
