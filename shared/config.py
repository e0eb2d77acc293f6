"""Strict YAML configuration: frozen dataclasses, every key required, no unknown key.

Errors name the file, the line and the key path, and list the valid keys, e.g.
``deploy/config/stack.yaml:12: motor_sim.kp_x: unknown key; valid keys: kd, kp, ...``.
"""
from __future__ import annotations

import dataclasses
import math
import re
import types
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import yaml

from shared.errors import ConfigError

REPO_ROOT = Path(__file__).resolve().parent.parent
DEFAULT_CONFIG = REPO_ROOT / "deploy" / "config" / "stack.yaml"


# --------------------------------------------------------------------------- dataclasses
@dataclass(frozen=True)
class TransportConfig:
    namespace: str          #: first key segment ("wbmpc")
    robot: str              #: second key segment ("humanoid")
    zenoh_config: str       #: Zenoh JSON5 template, relative to the repository root
    host: str               #: address every service listens on ("127.0.0.1")
    base_port: int          #: service i listens on base_port + i (order of shared.topics.SERVICES)
    acl: bool               #: Zenoh access control (deploy/zenoh/acl.json5): only the commander publishes
                            #: cmd/*, only the planner plan; sessions authenticate by user/password
    credentials: str        #: per-run "user:password" dictionary of the sessions (transport.acl); "" = none
                            #: (wbmpc/stack.py writes one into the run folder)


@dataclass(frozen=True)
class LockstepConfig:
    delay_s: float          #: modelled computation delay of a plan [s]; a plan from t0 is usable at t0 + delay
    timeout_s: float        #: wall-clock wait for an expected message before a LockstepTimeout [s]


@dataclass(frozen=True)
class MotorSimConfig:
    kp: float               #: PD stiffness of eq. (15) [N m/rad], every joint
    kd: float               #: PD damping of eq. (15) [N m s/rad], every joint
    physics_dt: float       #: physics time step [s] (20 kHz = 5e-5)
    io_dt: float            #: state publication / setpoint period [s] (1 kHz = 1e-3)
    fall_height: float      #: torso height below which the robot has fallen [m]
    fall_tilt: float        #: torso tilt (angle of its z axis to vertical) above which it has fallen [rad]
    push_bodies: tuple[str, ...]  #: bodies that accept pushes
    setpoint_timeout_s: float  #: realtime: a held setpoint older than this [s] of sim time -> damping
    diag_period_s: float    #: wall-clock period of diag messages [s]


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

    kp_position: float      #: base position stiffness [1/s^2] (m/s^2 per m)
    kd_position: float      #: base linear velocity damping [1/s] (m/s^2 per m/s)
    kp_orientation: float   #: base orientation stiffness [1/s^2] (rad/s^2 per rad)
    kd_orientation: float   #: base angular velocity damping [1/s] (rad/s^2 per rad/s)


@dataclass(frozen=True)
class GaitConfig:
    period_s: float          #: gait cycle [s] at low speed
    period_min_s: float      #: gait cycle [s] at and above adapt_speed_hi
    adapt_speed_lo: float    #: commanded planar speed up to which the cycle is period_s [m/s]
    adapt_speed_hi: float    #: commanded planar speed from which the cycle is period_min_s [m/s]
    duty: float              #: stance fraction of a foot (0.5 < duty < 1: double support)
    heel_lead: float         #: phase by which the heel lifts before the toe
    toe_lag: float           #: phase by which the toe lands after the heel
    swing_height: float      #: apex of the swing height reference [m]
    min_dt_fraction: float   #: shortest knot interval after segmentation, as a fraction of dt
    command_deadband: float  #: |command| at or below which the robot stands [m/s, rad/s]


@dataclass(frozen=True)
class NmpcWeights:
    """Least-squares weights of the NMPC cost; the cost terms are keyed by these names."""

    velocity: float          #: base v_x, v_y (world) vs the command rotated by the reference yaw
    yaw_rate: float          #: base w_z vs the command
    height: float            #: base height vs the command
    roll_pitch: float        #: base roll and pitch vs 0
    yaw: float               #: base yaw vs measured yaw + w_z t
    base_velocity: float     #: base v_z, w_x, w_y vs 0
    posture: float           #: joint angles vs the nominal stance
    joint_velocity: float    #: joint rates vs 0
    force: float             #: contact forces vs weight shared by the stance contacts [1/N^2]
    torque: float            #: tau_0, tau_1 vs the static-balance torques [1/(N m)^2]
    torque_change: float     #: tau_0 vs the previous solution's tau_0 [1/(N m)^2]
    regularization: float    #: on every decision variable (keeps the Hessian positive definite)


@dataclass(frozen=True)
class LineSearchConfig:
    alphas: tuple[float, ...]   #: step sizes tried, largest first
    gamma_cost: float           #: filter: sufficient cost decrease per unit of violation
    gamma_violation: float      #: filter: sufficient violation decrease (fraction)
    max_violation: float        #: steps with a larger violation are rejected


@dataclass(frozen=True)
class NmpcConfig:
    qp_backend: Literal["osqp", "riccati"]  #: OSQP on the paper's QP, or Riccati-ADMM on its stagewise form
    integration: Literal["semi_implicit", "trapezoidal"]  #: q_k+1 = q_k + dt B v_k+1, or the paper's (3)
    admm_iters: int          #: fixed number of ADMM iterations per QP (no early termination)
    init_iterations: int     #: SQP iterations on the first tick (from the static-balance guess)
    osqp_rho: float
    osqp_sigma: float
    osqp_alpha: float
    osqp_scaling: int        #: OSQP Ruiz equilibration iterations (OSQP recomputes it at every update)
    force_scale: float       #: QP unit of the contact forces [N] (d = D d_tilde)
    torque_scale: float      #: QP unit of the joint torques [N m]
    joint_velocity_scale: float  #: QP unit of the joint rates [rad/s]
    collision: Literal["simple"]
    foot_distance_min: float  #: right foot (heel, toe) to the plane of the left foot's inner side [m]
    line_search: LineSearchConfig
    weights: NmpcWeights
    gait: GaitConfig


@dataclass(frozen=True)
class PlannerConfig:
    mode: Literal["static", "nmpc"]
    rate_hz: float          #: planner tick rate (lockstep: plans at multiples of 1/rate) [Hz]
    horizon_s: float        #: plan horizon [s]
    dt_s: float             #: nominal knot spacing [s]
    mu: float               #: friction coefficient used by the planner
    min_normal_force: float  #: lower bound on each stance contact's normal force in static balance [N]
    balance: BalanceConfig  #: base PD gains of static balance
    stance: StanceConfig
    nmpc: NmpcConfig
    diag_period_s: float
    delay_compensation: Literal["interpolate", "predict"]  #: plan from the measured state and
                            #: evaluate it forward in time, or solve from the state predicted at the
                            #: time the plan starts to be used (services/planner/predict.py)
    delay_transport_s: float  #: realtime, predict: transport allowance added to the tick estimate [s]


@dataclass(frozen=True)
class InterpolatorConfig:
    fallback_kd: float      #: damping gain of the fallback (kp = 0) [N m s/rad]
    diag_period_s: float
    hold: bool              #: blend into a static-balance stance hold when plans stop (else: damping)
    hold_after_s: float     #: the plan in use is this old (since its start) -> blend into the hold [s]
    hold_blend_s: float     #: duration of the blend from the last plan into the hold [s]
    resume_blend_s: float   #: duration of the blend from the hold back into fresh plans [s]
    hold_update_s: float    #: re-solve the static balance from the measured state this often [s]


@dataclass(frozen=True)
class RecorderConfig:
    queue_size: int         #: bounded queue between subscriber callbacks and the writer
    state_every: int        #: log one state in this many (1 kHz / state_every)
    setpoint_every: int     #: log one setpoint in this many


@dataclass(frozen=True)
class CommandLimits:
    vx: float               #: |v_x| limit [m/s]
    vy: float               #: |v_y| limit [m/s]
    wz: float               #: |w_z| limit [rad/s]
    height_min: float       #: [m]
    height_max: float       #: [m]
    push_force: float       #: |F| limit of a push [N]
    push_torque: float      #: |tau| limit of a push [N m]
    push_duration: float    #: longest push [s]
    default_height: float   #: torso height when a command gives none [m]


@dataclass(frozen=True)
class StackConfig:
    mode: Literal["realtime", "lockstep"]
    seed: int
    transport: TransportConfig
    lockstep: LockstepConfig
    motor_sim: MotorSimConfig
    planner: PlannerConfig
    interpolator: InterpolatorConfig
    recorder: RecorderConfig
    commands: CommandLimits


# --------------------------------------------------------------------------- strict loader
_FLOAT_RE = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)[eE][-+]?\d+")


def _where(source: str, node: yaml.Node | None) -> str:
    line = f":{node.start_mark.line + 1}" if node is not None else ""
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
        hints = typing.get_type_hints(cls)
        names = tuple(f.name for f in dataclasses.fields(cls))
        seen = {k: v for k, (_, v) in mapping_keys(node, source, path, names).items()}
        return cls(**{n: build(hints[n], seen[n], source, f"{path}.{n}" if path else n)
                      for n in names})
    if origin is Literal:
        val = _scalar(node, source, label)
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
            hint = typing.get_type_hints(type(obj))[parts[i]]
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
    if "mode" in overrides:
        cfg = override(cfg, f"mode={overrides.pop('mode')}")
    return dataclasses.replace(cfg, **overrides) if overrides else cfg
