"""Every message of the stack: msgpack maps, versioned, validated on decode.

Wire format: a msgpack map with string keys. Every message carries ``v`` (schema version),
``kind``, ``seq`` (per-publisher sequence number) and ``t_ns`` (simulated time in integer
nanoseconds, owned by motor_sim; see each message for which instant). Arrays travel as
``{"dtype": "<f8", "shape": [...], "data": <raw little-endian float64 bytes>}``. A field
whose name is an envelope key travels under another key (``State.v`` and ``Plan.v`` as ``vel``).

``decode_<kind>`` (or :func:`decode`) returns a frozen dataclass or raises :class:`MessageError`;
it never raises anything else, whatever the bytes. Checks: msgpack well-formed within size
limits, version, kind, every key present and no unknown key, types, array dtype and shape,
finiteness of every float.

Conventions (see ``shared/robot/README.md``):
- ``State.q`` (25,) is MuJoCo ``qpos``: base position [m] (world), base quaternion (w, x, y, z),
  18 joint angles [rad]. ``State.v`` (24,) is MuJoCo ``qvel``: base linear velocity in the
  *world* frame [m/s], base angular velocity in the *base* frame [rad/s], 18 joint rates [rad/s].
- Plans use the planner's coordinates: ``q`` = [p (3) world, Theta (3) = (roll, pitch, yaw) with
  R = Rz(yaw) Ry(pitch) Rx(roll), q_j (18)]; ``v`` = [base linear velocity (3) world, base angular
  velocity (3) world, q_dot_j (18)].
"""
from __future__ import annotations

import math
import reprlib
import zlib
from dataclasses import dataclass, field, fields
from typing import Any, Callable

import msgpack
import numpy as np

from shared.errors import MessageError
from shared.robot.layout import NJ, NQ, NV, NC


def crc_attachment(data: bytes) -> bytes:
    """The integrity attachment sent with a payload: its CRC-32, 4 bytes little endian."""
    return zlib.crc32(data).to_bytes(4, "little")

SCHEMA_VERSION = 1

_MAX_BYTES = 1 << 20          # 1 MiB: far above the largest message (a plan is ~20 kB)
_MAX_STR = 256
_MAX_DICT = 128          #: entries of a map field (a diag: motor_sim sends ~80)
_MAX_KNOTS = 256
_INT64 = (-(1 << 63), (1 << 63) - 1)

_REPR = reprlib.Repr()
_REPR.maxlevel = 3           # untrusted values can nest ~1000 deep: plain repr() recurses


def _show(x: Any) -> str:
    """Short, bounded repr of an untrusted decoded value for an error message."""
    return _REPR.repr(x)


# --------------------------------------------------------------------------- field specs
class _Spec:
    def decode(self, name: str, raw: Any) -> Any:  # pragma: no cover - interface
        raise NotImplementedError

    def encode(self, value: Any) -> Any:
        return value


class _Int(_Spec):
    def __init__(self, lo: int = _INT64[0], hi: int = _INT64[1]):
        self.lo, self.hi = lo, hi

    def decode(self, name, raw):
        if isinstance(raw, bool) or not isinstance(raw, int):
            raise MessageError(f"field {name!r}: expected int, got {type(raw).__name__}")
        if not self.lo <= raw <= self.hi:
            raise MessageError(f"field {name!r}: {raw} outside [{self.lo}, {self.hi}]")
        return raw

    def encode(self, value):
        return int(value)


class _Float(_Spec):
    def decode(self, name, raw):
        if isinstance(raw, bool) or not isinstance(raw, (int, float)):
            raise MessageError(f"field {name!r}: expected float, got {type(raw).__name__}")
        x = float(raw)
        if not math.isfinite(x):
            raise MessageError(f"field {name!r}: not finite ({x})")
        return x

    def encode(self, value):
        return float(value)


class _Bool(_Spec):
    def decode(self, name, raw):
        if not isinstance(raw, bool):
            raise MessageError(f"field {name!r}: expected bool, got {type(raw).__name__}")
        return raw

    def encode(self, value):
        return bool(value)


class _Str(_Spec):
    def __init__(self, choices: tuple[str, ...] | None = None):
        self.choices = choices

    def decode(self, name, raw):
        if not isinstance(raw, str):
            raise MessageError(f"field {name!r}: expected str, got {type(raw).__name__}")
        if len(raw) > _MAX_STR:
            raise MessageError(f"field {name!r}: string longer than {_MAX_STR}")
        if self.choices is not None and raw not in self.choices:
            raise MessageError(f"field {name!r}: {raw!r} is not one of {list(self.choices)}")
        return raw


class _Array(_Spec):
    """float64 array; ``shape`` entries of ``None`` are free (bounded by ``_MAX_KNOTS``).

    Decoding is on the 1 kHz paths, so it is written for speed with the same checks: the array
    is a read-only view of the received bytes (no copy), checked for NaN and Inf in one pass."""

    def __init__(self, *shape: int | None):
        self.shape = shape
        self.ndim = len(shape)

    def decode(self, name, raw):
        if type(raw) is not dict or raw.keys() != _ARRAY_KEYS:
            raise MessageError(f"field {name!r}: expected an array map with dtype, shape, data")
        if raw["dtype"] != "<f8":
            raise MessageError(f"field {name!r}: dtype {_show(raw['dtype'])}, expected '<f8'")
        shp = raw["shape"]
        if type(shp) is not list or len(shp) != self.ndim:
            raise MessageError(f"field {name!r}: shape {_show(shp)} does not match {self._fmt()}")
        n = 1
        for got, want in zip(shp, self.shape):
            if type(got) is not int:
                raise MessageError(f"field {name!r}: shape {_show(shp)} does not match {self._fmt()}")
            if want is None:
                if not 0 <= got <= _MAX_KNOTS:
                    raise MessageError(f"field {name!r}: dimension {got} outside [0, {_MAX_KNOTS}]")
            elif got != want:
                raise MessageError(f"field {name!r}: shape {shp} does not match {self._fmt()}")
            n *= got
        data = raw["data"]
        if type(data) is not bytes:
            raise MessageError(f"field {name!r}: data must be bytes")
        if len(data) != 8 * n:
            raise MessageError(f"field {name!r}: {len(data)} bytes for shape {shp}")
        arr = np.frombuffer(data, dtype=_F8)          # read-only: a view of immutable bytes
        if self.ndim != 1:
            arr = arr.reshape(shp)
        if not np.isfinite(arr).all():
            raise MessageError(f"field {name!r}: contains NaN or Inf")
        return arr

    def encode(self, value):
        a = np.ascontiguousarray(value, dtype="<f8")
        return {"dtype": "<f8", "shape": list(a.shape), "data": a.tobytes()}

    def _fmt(self):
        return "(" + ", ".join("N" if s is None else str(s) for s in self.shape) + ")"


_ARRAY_KEYS = frozenset(("dtype", "shape", "data"))
_F8 = np.dtype("<f8")


class _FloatDict(_Spec):
    """str -> finite float (timings, residuals, margins)."""

    def decode(self, name, raw):
        if not isinstance(raw, dict) or len(raw) > _MAX_DICT:
            raise MessageError(f"field {name!r}: expected a map of at most {_MAX_DICT} entries")
        out = {}
        for k, x in raw.items():
            k = _STR.decode(f"{name}.key", k)
            out[k] = _FLOAT.decode(f"{name}.{k}", x)
        return out

    def encode(self, value):
        return {str(k): float(x) for k, x in value.items()}


class _ScalarDict(_Spec):
    """str -> int | float | bool | str (diag values)."""

    def decode(self, name, raw):
        if not isinstance(raw, dict) or len(raw) > _MAX_DICT:
            raise MessageError(f"field {name!r}: expected a map of at most {_MAX_DICT} entries")
        out = {}
        for k, x in raw.items():
            k = _STR.decode(f"{name}.key", k)
            if isinstance(x, bool):
                out[k] = x
            elif isinstance(x, int):
                out[k] = _INT.decode(f"{name}.{k}", x)
            elif isinstance(x, float):
                out[k] = _FLOAT.decode(f"{name}.{k}", x)
            elif isinstance(x, str):
                out[k] = _STR.decode(f"{name}.{k}", x)
            else:
                raise MessageError(f"field {name}.{k}: unsupported type {type(x).__name__}")
        return out

    def encode(self, value):
        out = {}
        for k, x in value.items():
            if isinstance(x, (bool, str)):
                out[str(k)] = x
            elif isinstance(x, (int, np.integer)):
                out[str(k)] = int(x)
            else:
                out[str(k)] = float(x)
        return out


_STR, _FLOAT, _INT = _Str(), _Float(), _Int()
_SEQ = _Int(0, _INT64[1])
_TNS = _Int(0, _INT64[1])


# --------------------------------------------------------------------------- messages
class Message:
    """Base of every message: ``KIND`` plus a field spec per dataclass field."""

    KIND: str = ""
    SPEC: dict[str, _Spec] = {}
    WIRE: dict[str, str] = {}   #: field name -> wire key, for names taken by the envelope
    OPTIONAL: frozenset[str] = frozenset()   #: fields a version-1 sender may omit (added later;
                                             #: the dataclass default stands in)

    def encode(self) -> bytes:
        t = self._table()
        body = {"v": SCHEMA_VERSION, "kind": self.KIND}
        d = self.__dict__
        for name, wire, spec in t[1]:
            body[wire] = spec.encode(d[name])
        return msgpack.packb(body, use_bin_type=True)

    def check(self) -> None:
        """Extra cross-field checks (raise MessageError)."""

    @classmethod
    def _table(cls) -> tuple:
        """(wire keys, ((field, wire key, spec), ...)) of this class, built once."""
        t = cls.__dict__.get("_TABLE")
        if t is None:
            names = [f.name for f in fields(cls)]
            if set(names) != set(cls.SPEC):
                raise MessageError(f"{cls.__name__}: SPEC keys {sorted(cls.SPEC)} != fields {names}")
            items = tuple((n, cls.WIRE.get(n, n), cls.SPEC[n]) for n in names)
            t = (frozenset(w for _, w, _ in items) | {"v", "kind"}, items)
            cls._TABLE = t
        return t

    @classmethod
    def decode(cls, data: bytes) -> "Message":
        body = _unpack(data)
        if body.get("kind") != cls.KIND:
            raise MessageError(f"kind {_show(body.get('kind'))}, expected {cls.KIND!r}")
        return cls._from_body(body)

    @classmethod
    def _from_body(cls, body: dict) -> "Message":
        want, items = cls._table()
        if body.keys() != want:
            missing = want - set(body) - {cls.WIRE.get(n, n) for n in cls.OPTIONAL}
            unknown = set(body) - want
            if missing or unknown:
                raise MessageError(f"{cls.KIND}: missing keys {sorted(missing)}, unknown keys "
                                   f"{sorted(map(str, unknown))}; valid keys {sorted(want)}")
        vals = {name: spec.decode(name, body[wire]) for name, wire, spec in items if wire in body}
        if len(vals) < len(items) or "__post_init__" in cls.__dict__:
            msg = cls(**vals)                  # defaults of absent optional fields, derived fields
        else:
            msg = object.__new__(cls)          # a frozen dataclass: fill it without __init__
            msg.__dict__.update(vals)
        msg.check()
        return msg


def _unpack(data: Any) -> dict:
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise MessageError(f"expected bytes, got {type(data).__name__}")
    size = data.nbytes if isinstance(data, memoryview) else len(data)
    if size > _MAX_BYTES:
        raise MessageError(f"message of {size} bytes exceeds {_MAX_BYTES}")
    try:
        body = msgpack.unpackb(bytes(data), raw=False, strict_map_key=True,
                               max_bin_len=_MAX_BYTES, max_str_len=_MAX_BYTES,
                               max_array_len=4096, max_map_len=4096, max_ext_len=0)
    except Exception as e:  # msgpack raises several unrelated types on bad bytes
        raise MessageError(f"not a valid msgpack message: {type(e).__name__}: {e}") from None
    if not isinstance(body, dict):
        raise MessageError(f"expected a msgpack map, got {type(body).__name__}")
    v = body.get("v")
    if type(v) is not int or v != SCHEMA_VERSION:  # not True / 1.0, which equal 1
        raise MessageError(f"schema version {_show(v)}, this build reads version {SCHEMA_VERSION}")
    return body


@dataclass(frozen=True, eq=False)
class State(Message):
    """Plant state at simulated time ``t_ns``, published by motor_sim at 1 kHz."""

    KIND = "state"
    seq: int
    t_ns: int
    q: np.ndarray      #: (25,) MuJoCo qpos (see module doc)
    v: np.ndarray      #: (24,) MuJoCo qvel (see module doc)
    fell: bool         #: torso height or tilt out of bounds at this or an earlier tick
    SPEC = {"seq": _SEQ, "t_ns": _TNS, "q": _Array(NQ), "v": _Array(NV), "fell": _Bool()}
    WIRE = {"v": "vel"}     # "v" is the schema version

    def check(self):
        w, x, y, z = self.q[3:7].tolist()
        n = math.sqrt(w * w + x * x + y * y + z * z)
        if abs(n - 1.0) > 1e-6:
            raise MessageError(f"state: base quaternion norm {n:.9f}, expected 1")


PLAN_MODES = ("static", "nmpc")


@dataclass(frozen=True, eq=False)
class Plan(Message):
    """A planned trajectory solved from the state at ``t_ns`` (= t0)."""

    KIND = "plan"
    seq: int
    t_ns: int               #: t0: simulated time of the state the plan was solved from [ns]
    mode: str               #: 'static' (balance) or 'nmpc'
    backend: str            #: QP backend that produced it ('osqp', ...)
    knots_s: np.ndarray     #: (K,) knot times relative to t0 [s], knots_s[0] == 0, increasing
    q: np.ndarray           #: (K, 24) planner coordinates (see module doc)
    v: np.ndarray           #: (K, 24)
    tau: np.ndarray         #: (KT, 18) joint torques at knots 0..KT-1 [N m]
    forces: np.ndarray      #: (K-1, 4, 3) contact forces, world frame [N], order CONTACTS
    contact: np.ndarray     #: (K-1, 4) contact schedule, 1 stance / 0 swing
    timing_ms: dict         #: e.g. qp_data, qp_step, line_search, total [ms]
    residuals: dict         #: e.g. primal, dual (QP residuals)
    margins: dict           #: minimum constraint margins (friction, joint limits, collision, ...)
    t_start_ns: int = -1    #: the time knot 0 stands for [ns] (>= t_ns; the plan is evaluated at
                            #: t - t_start_ns); -1 or absent on the wire: t_ns (no prediction)
    SPEC = {"seq": _SEQ, "t_ns": _TNS, "mode": _Str(PLAN_MODES), "backend": _Str(),
            "knots_s": _Array(None), "q": _Array(None, NV), "v": _Array(None, NV),
            "tau": _Array(None, NJ), "forces": _Array(None, NC, 3), "contact": _Array(None, NC),
            "timing_ms": _FloatDict(), "residuals": _FloatDict(), "margins": _FloatDict(),
            "t_start_ns": _Int(-1, _INT64[1])}
    WIRE = {"v": "vel"}     # "v" is the schema version
    OPTIONAL = frozenset({"t_start_ns"})

    def __post_init__(self):
        if self.t_start_ns < 0:
            object.__setattr__(self, "t_start_ns", self.t_ns)

    def check(self):
        if self.t_start_ns < self.t_ns:
            raise MessageError("plan: t_start_ns must not be before t_ns")
        k = self.knots_s.shape[0]
        if k < 2:
            raise MessageError("plan: needs at least 2 knots")
        if self.knots_s[0] != 0.0 or np.any(np.diff(self.knots_s) <= 0):
            raise MessageError("plan: knots_s must start at 0 and increase strictly")
        if self.q.shape[0] != k or self.v.shape[0] != k:
            raise MessageError(f"plan: q and v need {k} rows (one per knot)")
        if not 1 <= self.tau.shape[0] <= k:
            raise MessageError(f"plan: tau needs 1..{k} rows")
        if self.forces.shape[0] != k - 1 or self.contact.shape[0] != k - 1:
            raise MessageError(f"plan: forces and contact need {k - 1} rows")

    @property
    def horizon_s(self) -> float:
        return float(self.knots_s[-1])


def _no_ahead() -> np.ndarray:
    a = np.zeros((0, 3, NJ))
    a.flags.writeable = False
    return a


@dataclass(frozen=True, eq=False)
class Setpoint(Message):
    """Joint setpoint for the 1 ms tick that starts at simulated time ``t_ns`` (the time of the
    state it was computed from), and optionally a window of the setpoints of the ticks after it.

    ``ahead[j]`` = (q_des, qd_des, tau_ff) for the tick at ``t_ns + (j + 1) step_ns``, with the
    same gains and plan: the plan evaluated at those times, so a plant whose next setpoint is late
    still steps each tick with its own interpolated setpoint (the realtime window, see
    services/interpolator/step.py). Empty (``step_ns`` 0): one tick, as in lockstep."""

    KIND = "setpoint"
    seq: int
    t_ns: int
    plan_seq: int           #: seq of the plan it was interpolated from, -1 in fallback
    fallback: bool          #: damping fallback (no usable plan)
    q_des: np.ndarray       #: (18,) [rad]
    qd_des: np.ndarray      #: (18,) [rad/s]
    tau_ff: np.ndarray      #: (18,) [N m]
    kp: np.ndarray          #: (18,) [N m/rad]
    kd: np.ndarray          #: (18,) [N m s/rad]
    ahead: np.ndarray = field(default_factory=_no_ahead)   #: (W-1, 3, 18) the next ticks' setpoints
    step_ns: int = 0        #: tick spacing of ``ahead`` [ns] (0 when it is empty)
    SPEC = {"seq": _SEQ, "t_ns": _TNS, "plan_seq": _Int(-1, _INT64[1]), "fallback": _Bool(),
            "q_des": _Array(NJ), "qd_des": _Array(NJ), "tau_ff": _Array(NJ),
            "kp": _Array(NJ), "kd": _Array(NJ), "ahead": _Array(None, 3, NJ),
            "step_ns": _Int(0, _INT64[1])}
    OPTIONAL = frozenset({"ahead", "step_ns"})

    def check(self):
        if self.kp.min() < 0 or self.kd.min() < 0:
            raise MessageError("setpoint: gains must be non-negative")
        if (self.ahead.shape[0] > 0) != (self.step_ns > 0):
            raise MessageError("setpoint: step_ns must be positive exactly when ahead is not empty")

    @property
    def ticks(self) -> int:
        """Ticks the message has setpoints for (1 + len(ahead))."""
        return 1 + self.ahead.shape[0]

    @property
    def end_ns(self) -> int:
        """Start of the last tick it has a setpoint for [ns]."""
        return self.t_ns + self.ahead.shape[0] * self.step_ns

    def index(self, t_ns: int) -> int | None:
        """Which of its ticks ``t_ns`` is (0: ``t_ns`` itself, j: ``ahead[j - 1]``), None if none."""
        d = t_ns - self.t_ns
        if d == 0:
            return 0
        if d < 0 or self.step_ns <= 0 or d % self.step_ns or d // self.step_ns > self.ahead.shape[0]:
            return None
        return d // self.step_ns

    def at(self, t_ns: int) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """(q_des, qd_des, tau_ff) for the tick at ``t_ns``, None if the window has none for it."""
        j = self.index(t_ns)
        if j is None:
            return None
        if j == 0:
            return self.q_des, self.qd_des, self.tau_ff
        a = self.ahead[j - 1]
        return a[0], a[1], a[2]


@dataclass(frozen=True, eq=False)
class VelocityCommand(Message):
    """Velocity and torso-height command, effective from simulated time ``t_apply_ns``."""

    KIND = "cmd_velocity"
    seq: int
    t_ns: int               #: sender's clock when sent [ns] (informational)
    t_apply_ns: int         #: simulated time from which it applies; 0 = on receipt
    vx: float               #: forward velocity [m/s] (heading frame)
    vy: float               #: lateral velocity [m/s] (heading frame)
    wz: float               #: yaw rate [rad/s]
    height: float           #: torso (base) height [m]
    SPEC = {"seq": _SEQ, "t_ns": _TNS, "t_apply_ns": _TNS, "vx": _Float(), "vy": _Float(),
            "wz": _Float(), "height": _Float()}


@dataclass(frozen=True, eq=False)
class Push(Message):
    """External wrench on a body of the plant, from ``t_apply_ns`` for ``duration_s``."""

    KIND = "cmd_push"
    seq: int
    t_ns: int
    t_apply_ns: int         #: simulated start time; 0 = at the next tick after receipt
    body: str               #: MuJoCo body name
    force: np.ndarray       #: (3,) world frame [N], applied at the body's centre of mass
    torque: np.ndarray      #: (3,) world frame [N m]
    duration_s: float       #: [s]
    SPEC = {"seq": _SEQ, "t_ns": _TNS, "t_apply_ns": _TNS, "body": _Str(),
            "force": _Array(3), "torque": _Array(3), "duration_s": _Float()}

    def check(self):
        if self.duration_s <= 0:
            raise MessageError("push: duration_s must be positive")


CONTROL_ACTIONS = ("start", "stop", "reset")   #: reset: a new episode (motor_sim, realtime)


@dataclass(frozen=True, eq=False)
class Control(Message):
    """Run control from the orchestrator: start the simulation (lockstep) or stop it.

    ``t_ns`` is the simulated time when it was sent (0 before the start)."""

    KIND = "control"
    seq: int
    t_ns: int
    action: str
    duration_s: float       #: simulated duration of the run [s]; 0 = unbounded
    SPEC = {"seq": _SEQ, "t_ns": _TNS, "action": _Str(CONTROL_ACTIONS), "duration_s": _Float()}


@dataclass(frozen=True, eq=False)
class Diag(Message):
    """Counters and figures of one service (flat map of scalars)."""

    KIND = "diag"
    seq: int
    t_ns: int               #: latest simulated time the service has seen [ns]
    service: str
    values: dict
    SPEC = {"seq": _SEQ, "t_ns": _TNS, "service": _Str(), "values": _ScalarDict()}


MESSAGE_TYPES: dict[str, type[Message]] = {
    c.KIND: c for c in (State, Plan, Setpoint, VelocityCommand, Push, Control, Diag)}


def decode(data: bytes) -> Message:
    """Decode any message by its ``kind``; raises MessageError on anything invalid."""
    body = _unpack(data)
    kind = body.get("kind")
    cls = MESSAGE_TYPES.get(kind) if isinstance(kind, str) else None
    if cls is None:
        raise MessageError(f"unknown kind {_show(kind)}; valid kinds {sorted(MESSAGE_TYPES)}")
    return cls._from_body(body)


DECODERS: dict[str, Callable[[bytes], Message]] = {k: c.decode for k, c in MESSAGE_TYPES.items()}
