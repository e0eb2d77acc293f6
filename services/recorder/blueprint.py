"""The layout a recording opens with, the entities its views show and their styles.

One screen (laid out for 1600 x 1000, no scrolling), left to right:

- the robot in 3D, the camera following the base (``tracking_entity``), the plan (torso path
  green, contact points and knot-0 force arrows coloured per contact point: left foot red/orange,
  right foot blue/cyan, the colours of the feet everywhere), the measured torso and feet trails;
  under it the contact schedule (one lane per foot: stance, heel, toe, swing; the episode, the
  interpolator's mode, up/fell), the swing phase per foot, and the events (commands, pushes,
  resets, falls, services appearing and disappearing);
- the velocity command held as steps (orange) next to the measured base velocity in the heading
  frame (blue): vx, vy, wz and the torso height, one plot each;
- measured joint positions (blue) against the setpoints (orange), one plot per leg joint;
- the planner's tick times with its measured period as a line, its rate, the real-time factor and
  the problems per second (overruns, stance hold and damping ticks, drops);
- behind tabs: constraint margins one plot per unit, QP residuals as log10, CPU per service,
  every diag counter as a rate, the arms, the feed-forward torques.

All time axes are linked: zooming one zooms all. Styles (colours, names, step interpolation) are
logged as static data by :func:`log_styles`, so a view of the same entity elsewhere looks the
same.
"""
from __future__ import annotations

import rerun as rr
import rerun.blueprint as rrb

from shared.robot.layout import CONTACTS, FEET, JOINT_NAMES

from services.recorder.derived import CONTACT_STATES, LIMB_JOINTS, LIMBS, MARGIN_GROUPS

# ----------------------------------------------------------------------------- entity paths
BASE = "/robot/base"
STATE = {"vx": "/state/base_vx", "vy": "/state/base_vy", "wz": "/state/base_wz",
         "height": "/state/base_height"}
COMMAND = {k: f"/cmd/velocity/{k}" for k in ("vx", "vy", "wz", "height")}
FELL = "/state/fell"
CONTACT = {f: f"/contact/{f}" for f in FEET}              #: StateChange per foot
SWING_PHASE = "/swing_phase"                              #: one series per foot
MODES = {"episode": "/modes/episode", "interpolator": "/modes/interpolator", "robot": "/modes/robot",
         "planner": "/modes/planner"}
EVENTS = {"episode": "/events/episode", "fall": "/events/fall"}
LEGS, ARMS = ("left_leg", "right_leg"), ("left_arm", "right_arm")
LEG_JOINTS = tuple(JOINT_NAMES[i] for limb in LEGS for i in LIMBS[limb])
#: one entity per limb, one series per joint (a leg's joint plots show one series each, by
#: ``visible_series``: one entity per joint would make ~30 % more chunks)
LIMB_Q = {limb: f"/joints/{limb}/q" for limb in LIMBS}
LIMB_Q_DES = {limb: f"/joints/{limb}/q_des" for limb in LIMBS}
PLAN_TIMING = "/plan/timing"
COLLISION_MEASURED = "/collision/measured"   #: the plant's distances per group (from the logged poses)
COLLISION_PLANNED = "/collision/planned"     #: the plans' smallest predicted distance per group
PLANNER_TICK = "/planner/tick"                             #: the plan's total compute time [ms]
PLANNER_PERIOD = "/planner/period"
PLANNER_RATE = "/planner/rate"                             #: plans per second of simulated time
PLANNER_RATE_DIAG = "/planner/rate_diag"                   #: the planner's own rate (wall clock)
MARGINS = {g: f"/plan/margins/{g}" for g in MARGIN_GROUPS}
RESIDUALS_LOG10 = "/plan/residuals_log10"
REALTIME_FACTOR = "/health/realtime_factor"
SERVICES = ("planner", "interpolator", "motor_sim", "recorder", "commander")


def cpu_path(service: str) -> str:
    return f"/health/cpu/{rr.escape_entity_path_part(service)}"


def problems_path(service: str) -> str:
    return f"/health/problems/{rr.escape_entity_path_part(service)}"


def rates_path(service: str) -> str:
    return f"/rates/{rr.escape_entity_path_part(service)}"


#: the counters shown per second in the front "problems" view, per service
PROBLEMS = {"planner": ("overruns",),
            "interpolator": ("fallback_ticks", "hold_ticks"),
            "motor_sim": ("overruns", "setpoint_timeouts"),
            "recorder": ("dropped_queue",)}

# ----------------------------------------------------------------------------- colours
MEASURED = [80, 160, 255]
COMMANDED = [255, 150, 40]
FOOT_COLORS = {"left_foot": [230, 80, 60], "right_foot": [60, 120, 230]}
#: per contact point, in CONTACTS order (left_toe, left_heel, right_toe, right_heel)
CONTACT_COLORS = {"left_toe": [240, 160, 60], "left_heel": [230, 80, 60],
                  "right_toe": [60, 190, 230], "right_heel": [60, 120, 230]}
TORSO_ACTUAL = [250, 200, 40]
TORSO_PLAN = [60, 220, 140]
PUSH = [255, 0, 255]
SERVICE_COLORS = {"planner": [60, 200, 120], "interpolator": [240, 160, 60],
                  "motor_sim": [80, 160, 255], "recorder": [170, 170, 170], "commander": [200, 120, 230]}
PERIOD = [200, 200, 200]
_ARM_PALETTE = [[230, 90, 80], [240, 180, 60], [120, 200, 90], [80, 170, 240]]
_STATE_COLORS = {"stance": None, "heel": None, "toe": None, "swing": [70, 70, 70]}


def _lighter(c, f=0.55):
    return [int(x + (255 - x) * f) for x in c]


def contact_colors() -> list[list[int]]:
    return [CONTACT_COLORS[c] for c in CONTACTS]


def log_styles(rec: rr.RecordingStream) -> None:
    """Static names, colours and line styles of the plotted entities (logged with the model)."""
    def lines(path, names, colors, widths=None, step=False):
        rec.log(path, rr.SeriesLines(names=names, colors=colors, widths=widths,
                                     interpolation_mode="StepAfter" if step else None), static=True)
    for k in STATE:
        lines(STATE[k], [f"measured {k}"], [MEASURED], [2.0])
        lines(COMMAND[k], [f"command {k}"], [COMMANDED], [2.0], step=True)
    lines(FELL, ["fell"], [[230, 60, 60]], [2.0], step=True)
    for limb in LEGS:                   # per joint plot: measured blue, setpoint orange
        names = LIMB_JOINTS[limb]
        lines(LIMB_Q[limb], list(names), [MEASURED] * len(names), [2.0] * len(names))
        lines(LIMB_Q_DES[limb], [f"{n} setpoint" for n in names], [COMMANDED] * len(names),
              [1.5] * len(names), step=True)
    for limb in ARMS:
        names = LIMB_JOINTS[limb]
        lines(LIMB_Q[limb], list(names), _ARM_PALETTE, [2.0] * len(names))
        lines(LIMB_Q_DES[limb], [f"{n} setpoint" for n in names], [_lighter(c) for c in _ARM_PALETTE],
              [1.0] * len(names), step=True)
    lines(SWING_PHASE, [f"{f} swing phase" for f in FEET], [FOOT_COLORS[f] for f in FEET], [2.0, 2.0])
    lines(PLANNER_TICK, ["tick (total)"], [SERVICE_COLORS["planner"]], [2.0])
    lines(PLANNER_PERIOD, ["period (measured)"], [PERIOD], [2.0], step=True)
    lines(PLANNER_RATE, ["plans per sim second"], [SERVICE_COLORS["planner"]], [2.0], step=True)
    lines(PLANNER_RATE_DIAG, ["planner's rate (wall clock)"], [PERIOD], [2.0])
    lines(REALTIME_FACTOR, ["real-time factor"], [SERVICE_COLORS["motor_sim"]], [2.0])
    for s in SERVICES:
        lines(cpu_path(s), [s], [SERVICE_COLORS[s]], [2.0])
    for f in FEET:
        colors = {"stance": FOOT_COLORS[f], "heel": _lighter(FOOT_COLORS[f], 0.35),
                  "toe": _lighter(FOOT_COLORS[f], 0.6), "swing": _STATE_COLORS["swing"]}
        rec.log(CONTACT[f], rr.StateConfiguration(values=list(CONTACT_STATES),
                                                  colors=[colors[s] for s in CONTACT_STATES]), static=True)
    rec.log(MODES["interpolator"], rr.StateConfiguration(
        values=["none", "plan", "blend", "hold", "damping"],
        colors=[[90, 90, 90], [60, 200, 120], [240, 200, 60], [240, 150, 40], [230, 60, 60]]), static=True)
    rec.log(MODES["robot"], rr.StateConfiguration(values=["up", "fell"], colors=[[60, 200, 120], [230, 60, 60]]),
            static=True)
    # the plans' knot spacing: the NMPC at planner.dt_s, or the coarse one for slow ticks (planner.coarse;
    # other spacings in the default colour)
    rec.log(MODES["planner"], rr.StateConfiguration(values=["static", "dt 25 ms", "dt 50 ms"],
                                                     colors=[[90, 90, 90], [60, 200, 120], [240, 200, 60]]), static=True)


# ----------------------------------------------------------------------------- layout
_LINKED = rrb.TimeAxis(link="LinkToGlobal")


def _plot(name: str, contents, **kw) -> rrb.TimeSeriesView:
    return rrb.TimeSeriesView(name=name, origin="/", contents=list(contents), axis_x=_LINKED, **kw)


def _legend(corner="LeftTop"):
    return rrb.PlotLegend(corner=corner)


_NO_LEGEND = rrb.PlotLegend(visible=False)


def _joint_plot(limb: str, k: int) -> rrb.TimeSeriesView:
    """Joint ``k`` of ``limb``: its series of the limb's measured and setpoint entities."""
    mask = [i == k for i in range(len(LIMBS[limb]))]
    only = rr.SeriesLines.from_fields(visible_series=mask).visualizer
    return _plot(_short(JOINT_NAMES[LIMBS[limb][k]]), [LIMB_Q[limb], LIMB_Q_DES[limb]], plot_legend=_NO_LEGEND,
                 overrides={LIMB_Q[limb]: only(), LIMB_Q_DES[limb]: only()})


def _short(joint: str) -> str:
    """'left_hip_pitch' -> 'L hip pitch' (titles of the small joint plots)."""
    side, name = joint.split("_", 1)
    return f"{side[0].upper()} {name.replace('_', ' ')}"


def default_blueprint() -> rrb.Blueprint:
    """The layout described in the module docstring."""
    robot = rrb.Spatial3DView(
        name="robot and plan (the camera follows the base)", origin="/",
        contents=["/robot/**", "/plan/torso", "/plan/feet", "/plan/forces", "/cmd/push"],
        # tracking only: an explicit eye position or look target keeps the camera where it is
        eye_controls=rrb.EyeControls3D(tracking_entity=BASE),
        line_grid=rrb.LineGrid3D(visible=True, spacing=0.25))
    lanes = rrb.StateTimelineView(
        name="contact schedule, episode, interpolator mode, knot spacing, up/fell",
        origin="/", contents=[*CONTACT.values(), *MODES.values()], time_view=_LINKED)
    swing = _plot("swing phase (0 lift-off, 1 touch-down)", [SWING_PHASE], plot_legend=_legend())
    events = rrb.TextLogView(name="events", origin="/",
                             contents=["/cmd/push/log", "/control", "/events/**", "/diag/alive/**"])
    left = rrb.Vertical(robot, lanes, swing, events, row_shares=[4.3, 2.6, 1.3, 1.5])

    units = {"vx": "m/s", "vy": "m/s", "wz": "rad/s", "height": "m"}
    velocity = rrb.Horizontal(*[_plot(f"{k} [{units[k]}]", [COMMAND[k], STATE[k]],
                                      plot_legend=_legend("RightBottom")) for k in ("vx", "vy", "wz", "height")])
    # one tab only: its label names the colours (the small plots have no room for a legend)
    legs = rrb.Tabs(rrb.Grid(*[_joint_plot(limb, k) for limb in LEGS for k in range(len(LIMBS[limb]))],
                             grid_columns=len(LEG_JOINTS) // 2,
                             name="leg joints [rad]: measured (blue) vs setpoint (orange)"))
    planner = rrb.Horizontal(
        _plot("tick vs period [ms]", [PLANNER_TICK, PLANNER_PERIOD], plot_legend=_legend(),
              axis_y=rrb.ScalarAxis(range=(0.0, 50.0))),      # the first tick (10 SQP iterations) is off the top
        _plot("plan rate [Hz]", [PLANNER_RATE, PLANNER_RATE_DIAG], plot_legend=_legend("RightBottom")),
        _plot("RT factor", [REALTIME_FACTOR], plot_legend=_legend("RightBottom")),
        _plot("problems [1/s]", ["/health/problems/**"], plot_legend=_legend()),
        column_shares=[3, 2.3, 2.3, 3])
    margins = rrb.Grid(*[_plot(f"{g.replace('_', ' ')} margin [{u}]", [MARGINS[g]], plot_legend=_legend())
                         for g, u in MARGIN_GROUPS.items() if g != "other"],
                       name="margins (one plot per unit)", grid_columns=3)
    more = rrb.Tabs(
        margins,
        _plot("self-collision distance [m]",
              [COLLISION_MEASURED, COLLISION_PLANNED], plot_legend=_legend()),
        rrb.Horizontal(_plot("tick breakdown [ms]", [PLAN_TIMING], plot_legend=_legend()),
                       _plot("residuals [log10]", [RESIDUALS_LOG10], plot_legend=_legend()),
                       name="tick, residuals"),
        _plot("CPU [cores]", ["/health/cpu/**"], plot_legend=_legend()),
        _plot("counters [1/s]", ["/rates/**"], plot_legend=_legend()),
        rrb.Horizontal(*[_plot(f"{limb.replace('_', ' ')} q [rad]", [LIMB_Q[limb], LIMB_Q_DES[limb]],
                               plot_legend=_legend("RightTop")) for limb in ARMS],
                       _plot("feed-forward torque [N m]", ["/setpoint/tau_ff"], plot_legend=_legend()),
                       name="arms, torque"),
        active_tab=0)
    right = rrb.Vertical(velocity, legs, planner, more, row_shares=[1.6, 2.3, 1.4, 1.8])
    return rrb.Blueprint(rrb.Horizontal(left, right, column_shares=[4, 6]),
                         rrb.TimePanel(state="collapsed", timeline="sim_time"),
                         rrb.BlueprintPanel(state="collapsed"), rrb.SelectionPanel(state="collapsed"))
