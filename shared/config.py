"""Strict YAML configuration: frozen dataclasses, every key required, no unknown key.

Errors name the file, the line and the key path, and list the valid keys, e.g.
``deploy/config/stack.yaml:12: motor_sim.kp_x: unknown key; valid keys: kd, kp, ...``.

Values are range-checked when loaded: a field annotated ``Annotated[float, Range(...)]`` (the aliases
``Positive``, ``NonNegative``, ...) must lie in its range, and the relations between fields of one
section (``RELATIONS``: e.g. ``planner.dt_s`` in (0, ``planner.horizon_s``]) must hold, e.g.
``deploy/config/stack.yaml:73: planner.nmpc.gait.duty: 1.5 is out of range; valid range (0.5, 1)``.
"""
from __future__ import annotations

import dataclasses
import functools
import math
import re
import types
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Callable, Literal

import yaml

from shared.errors import ConfigError

REPO_ROOT = Path(__file__).resolve().parent.parent
DEFAULT_CONFIG = REPO_ROOT / "deploy" / "config" / "stack.yaml"


# --------------------------------------------------------------------------- ranges
@dataclass(frozen=True)
class Range:
    """An interval of valid values: [lo, hi], each end open or closed, infinite by default."""

    lo: float = -math.inf
    hi: float = math.inf
    lo_open: bool = False
    hi_open: bool = False

    def __contains__(self, x: float) -> bool:
        above = x > self.lo if self.lo_open else x >= self.lo
        below = x < self.hi if self.hi_open else x <= self.hi
        return above and below

    def __str__(self) -> str:
        def num(v: float) -> str:
            return "inf" if v == math.inf else "-inf" if v == -math.inf else f"{v:g}"
        lo_b = "(" if self.lo_open or self.lo == -math.inf else "["
        hi_b = ")" if self.hi_open or self.hi == math.inf else "]"
        return f"{lo_b}{num(self.lo)}, {num(self.hi)}{hi_b}"


Positive = Annotated[float, Range(0.0, lo_open=True)]
NonNegative = Annotated[float, Range(0.0)]
Fraction = Annotated[float, Range(0.0, 1.0)]
OpenFraction = Annotated[float, Range(0.0, 1.0, lo_open=True, hi_open=True)]
Count = Annotated[int, Range(1)]                 #: an integer >= 1
NonNegativeInt = Annotated[int, Range(0)]


# --------------------------------------------------------------------------- dataclasses
@dataclass(frozen=True)
class TransportConfig:
    namespace: str          #: first key segment ("wbmpc")
    robot: str              #: second key segment ("humanoid")
    zenoh_config: str       #: Zenoh JSON5 template, relative to the repository root
    host: str               #: address every service listens on ("127.0.0.1")
    base_port: Annotated[int, Range(1, 65535)]  #: service i listens on base_port + i (order of shared.topics.SERVICES)
    acl: bool               #: Zenoh access control (deploy/zenoh/acl.json5): only the commander publishes
                            #: cmd/*, only the planner plan; sessions authenticate by user/password
    credentials: str        #: per-run "user:password" dictionary of the sessions (transport.acl); "" = none
                            #: (wbmpc/stack.py writes one into the run folder)


@dataclass(frozen=True)
class LockstepConfig:
    delay_s: NonNegative    #: modelled computation delay of a plan [s]; a plan from t0 is usable at t0 + delay
    timeout_s: Positive     #: wall-clock wait for an expected message before a LockstepTimeout [s]


@dataclass(frozen=True)
class CpuConfig:
    placement: Literal["auto", "off"]  #: realtime services on >= 2 CPUs: auto puts the planner's
    #: solver thread alone on the last CPU and every other thread of the stack on the others (off: the
    #: kernel places them)


@dataclass(frozen=True)
class MotorSimConfig:
    kp: NonNegative         #: PD stiffness of eq. (15) [N m/rad], every joint
    kd: NonNegative         #: PD damping of eq. (15) [N m s/rad], every joint
    physics_dt: Positive    #: physics time step [s] (20 kHz = 5e-5)
    io_dt: Positive         #: state publication / setpoint period [s] (1 kHz = 1e-3)
    fall_height: NonNegative  #: torso height below which the robot has fallen [m]
    fall_tilt: Annotated[float, Range(0.0, math.pi, lo_open=True)]  #: torso tilt (angle of its z axis to vertical) above which it has fallen [rad]
    push_bodies: tuple[str, ...]  #: bodies that accept pushes
    setpoint_timeout_s: Positive  #: realtime: a held setpoint older than this [s] of sim time -> damping
    diag_period_s: Positive  #: wall-clock period of diag messages [s]
    realtime_batch: bool    #: realtime with setpoint windows: step the ticks of one window period
    #: (``interpolator.window_every_ticks``) back to back per wake-up, then publish the state and sleep
    #: to the next deadline (``wakeup_ticks``); false: one tick per wake-up


@dataclass(frozen=True)
class StanceConfig:
    knee: float             #: knee flexion of the nominal stance [rad]
    shoulder_abad: float    #: nominal arm abduction [rad]
    elbow: float            #: nominal elbow angle [rad]


@dataclass(frozen=True)
class BalanceConfig:
    """Base PD of the static-balance controller (services/planner/static_balance.py):
    desired base acceleration a_des = kp e - kd v, e = base pose error relative to the feet,
    v = base velocity (world frame, linear and angular)."""

    kp_position: NonNegative     #: base position stiffness [1/s^2] (m/s^2 per m)
    kd_position: NonNegative     #: base linear velocity damping [1/s] (m/s^2 per m/s)
    kp_orientation: NonNegative  #: base orientation stiffness [1/s^2] (rad/s^2 per rad)
    kd_orientation: NonNegative  #: base angular velocity damping [1/s] (rad/s^2 per rad/s)


@dataclass(frozen=True)
class GaitConfig:
    period_s: Positive       #: gait cycle [s] at low speed
    period_min_s: Positive   #: gait cycle [s] at and above adapt_speed_hi
    adapt_speed_lo: NonNegative  #: commanded planar speed up to which the cycle is period_s [m/s]
    adapt_speed_hi: NonNegative  #: commanded planar speed from which the cycle is period_min_s [m/s]
    duty: Annotated[float, Range(0.5, 1.0, lo_open=True, hi_open=True)]  #: stance fraction of a foot (0.5 < duty < 1: double support)
    heel_lead: Annotated[float, Range(0.0, 0.5)]  #: phase by which the heel lifts before the toe
    toe_lag: Annotated[float, Range(0.0, 0.5)]    #: phase by which the toe lands after the heel
    swing_height: Annotated[float, Range(0.0, 0.3)]  #: apex of the swing height reference [m]
    min_dt_fraction: Annotated[float, Range(0.0, 1.0, lo_open=True)]  #: shortest knot interval after segmentation, as a fraction of dt
    command_deadband: NonNegative  #: |command| at or below which the robot stands [m/s, rad/s]
    settle_speed: NonNegative      #: after a walk, stepping goes on while the base's planar speed ...
    settle_yaw_rate: NonNegative   #: ... or yaw rate, low-passed, is above these [m/s, rad/s]
    settle_time_s: Positive        #: time constant of that low-pass [s]
    push_step: bool                #: standing with no command, step in place when the capture point nears the support polygon's edge (a push)
    push_step_margin: Annotated[float, Range(-0.2, 0.2)]  #: ... when it is closer to the edge than this [m] (negative: outside by more than)


@dataclass(frozen=True)
class NmpcWeights:
    """Least-squares weights of the NMPC cost; the cost terms are keyed by these names."""

    velocity: NonNegative    #: base v_x, v_y (world) vs the command rotated by the reference yaw
    yaw_rate: NonNegative    #: base w_z vs the command
    height: NonNegative      #: base height vs the command
    roll_pitch: NonNegative  #: base roll and pitch vs 0
    yaw: NonNegative         #: base yaw vs measured yaw + w_z t
    base_velocity: NonNegative  #: base v_z, w_x, w_y vs 0
    posture: NonNegative     #: joint angles vs the nominal stance
    joint_velocity: NonNegative  #: joint rates vs 0
    force: NonNegative       #: contact forces vs weight shared by the stance contacts [1/N^2]
    torque: NonNegative      #: tau_0, tau_1 vs the static-balance torques [1/(N m)^2]
    torque_change: NonNegative  #: tau_0 vs the previous solution's tau_0 [1/(N m)^2]
    regularization: Positive  #: on every decision variable (keeps the Hessian positive definite)


@dataclass(frozen=True)
class LineSearchConfig:
    alphas: tuple[Annotated[float, Range(0.0, 1.0, lo_open=True)], ...]  #: step sizes tried, largest first
    gamma_cost: NonNegative     #: filter: sufficient cost decrease per unit of violation
    gamma_violation: Annotated[float, Range(0.0, 1.0, hi_open=True)]  #: filter: sufficient violation decrease (fraction)
    max_violation: Positive     #: steps with a larger violation are rejected


@dataclass(frozen=True)
class NmpcConfig:
    qp_backend: Literal["osqp", "riccati"]  #: OSQP on the paper's QP, or Riccati-ADMM on its stagewise form
    integration: Literal["semi_implicit", "trapezoidal"]  #: q_k+1 = q_k + dt B v_k+1, or the paper's (3)
    admm_iters: Count        #: fixed number of ADMM iterations per QP (no early termination)
    init_iterations: Count   #: SQP iterations on the first tick (from the static-balance guess)
    osqp_rho: Positive
    osqp_sigma: Positive
    osqp_alpha: Annotated[float, Range(0.0, 2.0, lo_open=True, hi_open=True)]  #: ADMM relaxation
    osqp_scaling: NonNegativeInt  #: OSQP Ruiz equilibration iterations (OSQP recomputes it at every update)
    riccati_scaling: NonNegativeInt  #: Riccati-ADMM: Ruiz passes of the structure-keeping equilibration
    #: of each stagewise QP (services/planner/qp/equilibrate.py); 0: none
    riccati_precision: Literal["single", "double"]  #: Riccati-ADMM: scalar type of the x-update's products
    #: with the factorisation (float copies, the dynamics summed in double; qp/admm_riccati.py)
    force_scale: Positive    #: QP unit of the contact forces [N] (d = D d_tilde)
    torque_scale: Positive   #: QP unit of the joint torques [N m]
    joint_velocity_scale: Positive  #: QP unit of the joint rates [rad/s]
    collision: Literal["simple", "full"]  #: self-collision model: a plane at the left foot, or 19 sphere pairs (--collision)
    foot_distance_min: NonNegative  #: simple model: right foot (heel, toe) to the plane of the left foot's inner side [m]
    collision_distance_scale: Positive  #: full model: QP unit of the sphere distances [m] (rows divided by it)
    collision_method: Literal["constraint", "barrier"]  #: (10) as QP constraints, or as a relaxed-barrier
                             #: penalty in the cost (nmpc/barrier.py; --collision-method)
    barrier_mu: Positive     #: barrier: weight of mu sum B(h) over the collision rows and knots
    barrier_delta: Positive  #: barrier: relaxation distance [m]: B is quadratic below it
    cbf: bool                #: control barrier function (11) on the collision rows at k = 0 (--cbf / --no-cbf)
    cbf_alpha1: Positive     #: CBF class-K gains: h_ddot + (a1 + a2) h_dot + a1 a2 h >= 0 [1/s]
    cbf_alpha2: Positive     #: [1/s]
    cbf_row_scale: Positive  #: the CBF rows (m/s^2) enter the QP multiplied by this times the nominal dt
    command_accel: NonNegative  #: the references reach the commanded planar velocity at this rate
                            #: (nmpc/command.py; 0: at once) [m/s^2]
    command_yaw_accel: NonNegative  #: ... and the commanded yaw rate at this one (0: at once) [rad/s^2]
    line_search: LineSearchConfig
    weights: NmpcWeights
    gait: GaitConfig


@dataclass(frozen=True)
class CoarseConfig:
    """Realtime: a second NMPC on the same horizon at a coarser knot spacing, planned with while
    the fine one's ticks are too long for the planner period (``services/planner/nmpc/coarse.py``)."""
    dt_s: NonNegative       #: the coarse NMPC's knot spacing; used only if above planner.dt_s (0: off) [s]
    slow_tick: Positive     #: to coarse when the median of the last ``window`` fine ticks is above
    #: this fraction of the planner period (1 / rate_hz)
    fast_tick: Positive     #: back to fine when the median of the last ``window`` coarse ticks times
    #: ``cost_ratio`` is below this fraction of the period (below slow_tick: the hysteresis) ...
    cost_ratio: Annotated[float, Range(1.0)]  #: the fine tick's time per coarse tick (measured here: 1.8)
    dwell_s: Positive       #: ... and at least this long after the switch to coarse; doubled (up to
    #: ``dwell_max_s``) each time fine does not last as long, back to dwell_s when it does [s of plant time]
    dwell_max_s: Positive   #: [s]
    window: Count           #: ticks in each median
    take_over_iterations: Count  #: SQP iterations of the first tick after a switch (``Nmpc.take_over``)


@dataclass(frozen=True)
class PlannerConfig:
    mode: Literal["static", "nmpc"]
    rate_hz: Positive       #: planner tick rate (lockstep: plans at multiples of 1/rate) [Hz]
    horizon_s: Positive     #: plan horizon [s]
    dt_s: Positive          #: nominal knot spacing [s]
    mu: Positive            #: friction coefficient used by the planner
    min_normal_force: NonNegative  #: lower bound on each stance contact's normal force in static balance [N]
    balance: BalanceConfig  #: base PD gains of static balance
    stance: StanceConfig
    nmpc: NmpcConfig
    diag_period_s: Positive  #: [s]
    delay_compensation: Literal["interpolate", "predict"]  #: plan from the measured state and
                            #: evaluate it forward in time, or solve from the state predicted at the
                            #: time the plan starts to be used (services/planner/predict.py)
    delay_joint_error: Literal["decay", "carry"]  #: predict: over the delay, a joint's error to the plan
                            #: decays as under the motor PD (motor_sim.kp, kd), or is carried unchanged
    delay_transport_s: NonNegative  #: realtime, predict: transport allowance added to the tick estimate
    #: (the interpolator's window period is added to it as well: ``plan_wait_s``) [s]
    coarse: CoarseConfig    #: realtime, nmpc: the coarser NMPC for slow ticks


@dataclass(frozen=True)
class InterpolatorConfig:
    fallback_kd: NonNegative  #: damping gain of the fallback (kp = 0) [N m s/rad]
    diag_period_s: Positive  #: [s]
    hold: bool              #: blend into a static-balance stance hold when plans stop (else: damping)
    hold_after_s: Positive  #: the plan in use is this old (since its start) -> blend into the hold [s]
    hold_blend_s: NonNegative  #: duration of the blend from the last plan into the hold [s]
    resume_blend_s: NonNegative  #: duration of the blend from the hold back into fresh plans [s]
    hold_update_s: Positive  #: re-solve the static balance from the measured state this often [s]
    hold_step: bool         #: a capture step in the hold when braking in the stance is not enough
    #: (the capture point still outside the feet 0.2 s into the full hold: services/interpolator/hold.py)
    window_ticks: Count     #: realtime: plant ticks per setpoint message, the first from the newest
    #: state and the next ones ahead of it (1: one setpoint per state, every state served)
    window_every_ticks: Count  #: realtime, window_ticks > 1: a window every this many plant ticks
    #: of wall time (< window_ticks, so the windows overlap and a late one is covered)


@dataclass(frozen=True)
class RecordLevel:
    """What one recording level keeps (counters per key, applied before decoding)."""
    state_every: Count      #: decode and log one state every this many plant ticks (1 kHz / state_every;
    #: realtime, a state every window_every_ticks: one in state_every / window_every_ticks of them)
    pose_every: Count       #: log the body poses of one logged state in this many
    setpoint_every: Count   #: one setpoint in this many
    plan_every: Count       #: one plan in this many
    diag_every: Count       #: one diag in this many, per service
    trajectory_log_s: Positive  #: re-log the recent base and feet paths this often [s of sim time]
    flush_s: Positive       #: wall period of sending the buffered data to the file (a SIGKILL loses
    #: at most this much; each flush makes one chunk per entity, and chunks cost memory until the
    #: segment is closed) [s]


@dataclass(frozen=True)
class RecorderConfig:
    level: Literal["off", "light", "full"]  #: what is recorded (`wbmpc up --record`); off: nothing
    queue_size: Count       #: bounded queue between subscriber callbacks and the writer
    segment_s: NonNegative  #: start a new .rrd segment after this much simulated time [s] (0: never)
    segment_mb: NonNegative  #: ... or once the segment holds this many MB (0: no size limit)
    keep_mb: NonNegative    #: cap on the total size of the segments kept, oldest deleted first [MB] (0: none)
    light: RecordLevel      #: the default for long sessions (<= 0.1 MB per second of stack time)
    full: RecordLevel       #: everything a short experiment needs


@dataclass(frozen=True)
class CommandLimits:
    vx: NonNegative         #: |v_x| limit [m/s]
    vy: NonNegative         #: |v_y| limit [m/s]
    wz: NonNegative         #: |w_z| limit [rad/s]
    height_min: Annotated[float, Range(0.0, 1.0, lo_open=True)]  #: [m]
    height_max: Annotated[float, Range(0.0, 1.0, lo_open=True)]  #: [m]
    push_force: NonNegative  #: |F| limit of a push [N]
    push_torque: NonNegative  #: |tau| limit of a push [N m]
    push_duration: Positive  #: longest push [s]
    default_height: Positive  #: torso height when a command gives none [m]


@dataclass(frozen=True)
class StackConfig:
    mode: Literal["realtime", "lockstep"]
    seed: NonNegativeInt
    transport: TransportConfig
    lockstep: LockstepConfig
    cpus: CpuConfig
    motor_sim: MotorSimConfig
    planner: PlannerConfig
    interpolator: InterpolatorConfig
    recorder: RecorderConfig
    commands: CommandLimits


# --------------------------------------------------------------------------- relations between fields
#: per section: (field, whether it is valid given the others, the valid values in words)
Relation = tuple[str, bool, str]


def _in(v: float, rng: Range, note: str) -> tuple[bool, str]:
    return v in rng, f"valid range {rng} ({note})"


def _planner_relations(c: PlannerConfig) -> list[Relation]:
    cd = c.coarse.dt_s
    coarse_ok = cd <= c.dt_s or (cd <= c.horizon_s and abs(c.horizon_s / cd - round(c.horizon_s / cd)) < 1e-9)
    return [("dt_s", *_in(c.dt_s, Range(0.0, c.horizon_s, lo_open=True), f"up to planner.horizon_s = {c.horizon_s:g}")),
            ("coarse.dt_s", coarse_ok, f"valid: up to planner.dt_s = {c.dt_s:g} (off: nothing coarser), or "
                                       f"above it, dividing planner.horizon_s = {c.horizon_s:g} into whole knots")]


def _coarse_relations(c: CoarseConfig) -> list[Relation]:
    return [("fast_tick", *_in(c.fast_tick, Range(0.0, c.slow_tick, lo_open=True, hi_open=True),
                               f"below planner.coarse.slow_tick = {c.slow_tick:g}")),
            ("dwell_max_s", *_in(c.dwell_max_s, Range(c.dwell_s), f"at least planner.coarse.dwell_s = {c.dwell_s:g}"))]


def _motor_sim_relations(c: MotorSimConfig) -> list[Relation]:
    return [("physics_dt", *_in(c.physics_dt, Range(0.0, c.io_dt, lo_open=True), f"up to motor_sim.io_dt = {c.io_dt:g}"))]


def _gait_relations(c: GaitConfig) -> list[Relation]:
    # a foot is flat (heel and toe down) on [toe_lag, duty - heel_lead) of its phase
    return [("heel_lead", *_in(c.heel_lead, Range(0.0, c.duty - c.toe_lag, hi_open=True),
                                f"heel_lead + toe_lag below duty = {c.duty:g}"))]


def _line_search_relations(c: LineSearchConfig) -> list[Relation]:
    ok = len(c.alphas) > 0 and all(b < a for a, b in zip(c.alphas, c.alphas[1:]))
    return [("alphas", ok, "valid: at least one step size, strictly decreasing")]


def _interpolator_relations(c: InterpolatorConfig) -> list[Relation]:
    ok = c.window_ticks == 1 or c.window_every_ticks < c.window_ticks
    return [("window_every_ticks", ok, f"below interpolator.window_ticks = {c.window_ticks} "
                                       f"(the windows must overlap) unless window_ticks is 1")]


def _command_relations(c: CommandLimits) -> list[Relation]:
    return [("height_max", *_in(c.height_max, Range(c.height_min, 1.0, lo_open=True),
                                 f"above commands.height_min = {c.height_min:g}")),
            ("default_height", *_in(c.default_height, Range(c.height_min, c.height_max),
                                     "commands.height_min to commands.height_max"))]


RELATIONS: dict[type, Callable[[Any], list[Relation]]] = {
    PlannerConfig: _planner_relations, CoarseConfig: _coarse_relations, MotorSimConfig: _motor_sim_relations, GaitConfig: _gait_relations,
    LineSearchConfig: _line_search_relations, CommandLimits: _command_relations,
    InterpolatorConfig: _interpolator_relations,
}


def check_relations(obj: Any, path: str, where: Callable[[str], str]) -> None:
    """The relations of section ``obj`` (at dotted ``path``) hold; ``where(field)``: "file:line"."""
    rel = RELATIONS.get(type(obj))
    for name, ok, valid in (rel(obj) if rel else ()):   # name: a field, or a dotted path to one
        if not ok:
            v = functools.reduce(getattr, name.split("."), obj)
            key = f"{path}.{name}" if path else name
            raise ConfigError(f"{where(name.split('.')[0])}: {key}: {list(v) if isinstance(v, tuple) else v!r} is out of "
                              f"range; {valid}")


def _check_all_relations(obj: Any, path: str, where: Callable[[str], str]) -> None:
    check_relations(obj, path, where)
    for f in dataclasses.fields(obj):
        child = getattr(obj, f.name)
        if dataclasses.is_dataclass(child):
            _check_all_relations(child, f"{path}.{f.name}" if path else f.name, where)


# --------------------------------------------------------------------------- strict loader
_FLOAT_RE = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)[eE][-+]?\d+")


def _where(source: str, node: yaml.Node | None) -> str:
    # an override's value (``--set key=value``) is one line of its own: no line number
    line = f":{node.start_mark.line + 1}" if node is not None and not source.startswith("override ") else ""
    return f"{source}{line}"


def _scalar(node: yaml.Node, source: str, path: str) -> Any:
    if not isinstance(node, yaml.ScalarNode):
        raise ConfigError(f"{_where(source, node)}: {path}: expected a scalar")
    try:
        return yaml.safe_load(yaml.serialize(node))
    except (yaml.YAMLError, ValueError, TypeError) as e:
        raise ConfigError(f"{_where(source, node)}: {path}: invalid value {node.value!r} "
                          f"({type(e).__name__})") from None


def mapping_keys(node: yaml.Node, source: str, path: str, required: tuple[str, ...],
                 optional: tuple[str, ...] = ()) -> dict[str, tuple[yaml.Node, yaml.Node]]:
    """Keys of a mapping node -> (key node, value node), strictly: a node that is not a mapping,
    an unknown, duplicate or missing key is a ConfigError naming file, line and key path."""
    label = path or "<root>"
    valid = required + optional
    if not isinstance(node, yaml.MappingNode):
        raise ConfigError(f"{_where(source, node)}: {label}: expected a mapping with keys "
                          f"{', '.join(valid)}")
    out: dict[str, tuple[yaml.Node, yaml.Node]] = {}
    for knode, vnode in node.value:
        key = knode.value if isinstance(knode, yaml.ScalarNode) else None
        kpath = f"{path}.{key}" if path else str(key)
        if key not in valid:
            raise ConfigError(f"{_where(source, knode)}: {kpath}: unknown key; "
                              f"valid keys: {', '.join(valid)}")
        if key in out:
            raise ConfigError(f"{_where(source, knode)}: {kpath}: duplicate key")
        out[key] = (knode, vnode)
    missing = [k for k in required if k not in out]
    if missing:
        raise ConfigError(f"{_where(source, node)}: {label}: missing keys {', '.join(missing)}; "
                          f"valid keys: {', '.join(valid)}")
    return out


def build(cls: Any, node: yaml.Node, source: str, path: str = "") -> Any:
    """Build ``cls`` (a dataclass or a field type) from a YAML node, strictly."""
    origin = typing.get_origin(cls)
    label = path or "<root>"
    if dataclasses.is_dataclass(cls):
        hints = typing.get_type_hints(cls, include_extras=True)
        names = tuple(f.name for f in dataclasses.fields(cls))
        seen = {k: v for k, (_, v) in mapping_keys(node, source, path, names).items()}
        obj = cls(**{n: build(hints[n], seen[n], source, f"{path}.{n}" if path else n)
                     for n in names})
        check_relations(obj, path, lambda n: _where(source, seen[n]))
        return obj
    if origin is Annotated:
        base, *meta = typing.get_args(cls)
        val = build(base, node, source, path)
        for rng in meta:
            if isinstance(rng, Range) and val not in rng:
                raise ConfigError(f"{_where(source, node)}: {label}: {val!r} is out of range; valid range {rng}")
        return val
    if origin is Literal:
        val = _scalar(node, source, label)
        if isinstance(val, bool) and node.value in typing.get_args(cls):
            val = node.value          # YAML 1.1 reads a plain off / on / yes / no as a boolean
        if val not in typing.get_args(cls):
            raise ConfigError(f"{_where(source, node)}: {label}: {val!r} is not one of "
                              f"{list(typing.get_args(cls))}")
        return val
    if origin is tuple:
        if not isinstance(node, yaml.SequenceNode):
            raise ConfigError(f"{_where(source, node)}: {label}: expected a list")
        (elem, _ellipsis) = typing.get_args(cls)
        return tuple(build(elem, n, source, f"{label}[{i}]") for i, n in enumerate(node.value))
    if origin in (typing.Union, types.UnionType):
        raise ConfigError(f"{label}: union types are not supported")  # pragma: no cover
    val = _scalar(node, source, label)
    if cls is bool:
        if not isinstance(val, bool):
            raise ConfigError(f"{_where(source, node)}: {label}: expected true or false, got {val!r}")
        return val
    if cls is int:
        if isinstance(val, bool) or not isinstance(val, int):
            raise ConfigError(f"{_where(source, node)}: {label}: expected an integer, got {val!r}")
        return val
    if cls is float:
        if isinstance(val, str) and _FLOAT_RE.fullmatch(val.strip()):
            val = float(val)          # PyYAML (YAML 1.1) reads 1.0e3 as a string
        if isinstance(val, bool) or not isinstance(val, (int, float)) or not math.isfinite(val):
            raise ConfigError(f"{_where(source, node)}: {label}: expected a finite number, got {val!r}")
        return float(val)
    if cls is str:
        if not isinstance(val, str):
            raise ConfigError(f"{_where(source, node)}: {label}: expected a string, got {val!r}")
        return val
    raise ConfigError(f"{label}: unsupported field type {cls!r}")  # pragma: no cover


def compose(text: str, source: str) -> yaml.Node:
    try:
        node = yaml.compose(text, Loader=yaml.SafeLoader)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        line = f":{mark.line + 1}" if mark is not None else ""
        raise ConfigError(f"{source}{line}: not valid YAML: {getattr(e, 'problem', e)}") from None
    if node is None:
        raise ConfigError(f"{source}: empty file")
    return node


def load_yaml(cls: Any, path: str | Path) -> Any:
    """Load a YAML file into ``cls`` strictly (ConfigError naming file, line and key)."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as e:
        raise ConfigError(f"{p}: cannot read: {e.strerror}") from None
    except UnicodeDecodeError as e:
        raise ConfigError(f"{p}: not UTF-8 text ({e.reason} at byte {e.start})") from None
    return build(cls, compose(text, str(p)), str(p))


def state_every_ticks(cfg: StackConfig) -> int:
    """motor_sim publishes its state every this many plant ticks: in realtime with windows
    (``interpolator.window_ticks`` > 1) one state per window, every ``window_every_ticks`` (each
    state wakes the interpolator for the window that starts at its tick; nothing else in realtime
    uses more than the newest state); else every tick (lockstep: each state gets its setpoint)."""
    ic = cfg.interpolator
    return ic.window_every_ticks if cfg.mode == "realtime" and ic.window_ticks > 1 else 1


def wakeup_ticks(cfg: StackConfig) -> int:
    """motor_sim steps this many plant ticks per wake-up of its loop (one deadline of its ticker
    each): in realtime with ``motor_sim.realtime_batch`` the ticks between two states
    (``state_every_ticks``: one window period), else 1. A batch runs back to back and its last
    state is published before the sleep, so the window computed from it has the whole sleep to come;
    each tick still takes the setpoints that came by then (tick by tick, as unbatched)."""
    return state_every_ticks(cfg) if cfg.mode == "realtime" and cfg.motor_sim.realtime_batch else 1


def plan_wait_s(cfg: StackConfig) -> float:
    """Up to how long a plan that came waits for the interpolator to take it [s]: the interpolator
    switches plans only in the window of the next state, one every ``state_every_ticks`` plant ticks
    (the planner's delay estimate adds it, ``planner.delay_transport_s`` being the transport)."""
    return state_every_ticks(cfg) * cfg.motor_sim.io_dt


def lockstep_period_ns(cfg: StackConfig) -> int:
    """The planner period [ns] in lockstep: plans are solved from the states at its multiples, so
    it must be a whole number of motor_sim ticks (io_dt)."""
    period = int(round(1e9 / cfg.planner.rate_hz))
    tick = int(round(cfg.motor_sim.io_dt * 1e9))
    if period % tick:
        raise ConfigError(f"planner.rate_hz = {cfg.planner.rate_hz}: in lockstep the planner period "
                          f"({period} ns) must be a multiple of motor_sim.io_dt ({tick} ns), e.g. "
                          f"100, 50, 40 or 25 Hz")
    return period


def override(cfg: Any, assignment: str) -> Any:
    """``cfg`` with one field replaced: ``"planner.mode=nmpc"`` (value parsed as YAML, checked strictly)."""
    key, sep, text = assignment.partition("=")
    if not sep or not key.strip():
        raise ConfigError(f"override {assignment!r}: expected dotted.key=value")
    parts = key.strip().split(".")

    def rec(obj: Any, i: int) -> Any:
        names = [f.name for f in dataclasses.fields(obj)]
        if parts[i] not in names:
            raise ConfigError(f"override {key}: unknown key {parts[i]!r}; valid keys: {', '.join(names)}")
        if i == len(parts) - 1:
            hint = typing.get_type_hints(type(obj), include_extras=True)[parts[i]]
            val = build(hint, compose(text if text.strip() else "''", f"override {key}"),
                        f"override {key}", key)
        else:
            child = getattr(obj, parts[i])
            if not dataclasses.is_dataclass(child):
                raise ConfigError(f"override {key}: {parts[i]!r} is not a section")
            val = rec(child, i + 1)
        return dataclasses.replace(obj, **{parts[i]: val})

    return rec(cfg, 0)


def load_stack_config(path: str | Path | None = None, sets: tuple[str, ...] = (),
                      **overrides: Any) -> StackConfig:
    """Load the stack configuration; ``sets`` are ``dotted.key=value`` overrides, keyword
    overrides replace top-level fields (mode, seed)."""
    cfg = load_yaml(StackConfig, path or DEFAULT_CONFIG)
    for s in sets:
        cfg = override(cfg, s)
    if sets:                       # the relations once all overrides are in (their order does not matter)
        keys = ", ".join(s.partition("=")[0].strip() for s in sets)
        _check_all_relations(cfg, "", lambda _name: f"override {keys}")
    if "mode" in overrides:
        cfg = override(cfg, f"mode={overrides.pop('mode')}")
    return dataclasses.replace(cfg, **overrides) if overrides else cfg
