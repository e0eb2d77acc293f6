"""Validation of velocity commands and pushes, and scenario files (pure: no Zenoh).

Policy: out-of-range or malformed input is **rejected** (:class:`CommandError`), never
clamped or coerced. A command that reaches the wire is exactly the one the user asked for;
a typo like ``--vx 15`` fails loudly instead of silently becoming ``vx = 1.5``. Limits are
inclusive: ``|vx| == limits.vx`` is accepted.

Scenario files (``scenarios/*.yaml``) are loaded strictly, like the stack configuration::

    name: stand_push              # str
    description: "..."            # str
    duration_s: 6.0               # default run duration [s], > 0
    events:                       # list; times non-decreasing, each 0 <= at <= duration_s
      - at: 0.0
        velocity: {vx: 0.0, vy: 0.0, wz: 0.0}                        # height optional
      - at: 2.0
        push: {body: base, force: [0.0, 40.0, 0.0], duration: 0.1}   # torque optional

Each event has exactly one of ``velocity`` / ``push``. Errors are :class:`ConfigError`
naming file, line and key path, e.g.
``scenarios/demo.yaml:7: events[1].push.body: 'torso' is not a push body; valid bodies: base, ...``.
"""
from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import yaml

from shared.config import CommandLimits, build, compose, mapping_keys
from shared.errors import CommandError, ConfigError
from shared.messages import Push, VelocityCommand

_INT64_MAX = (1 << 63) - 1


class FieldError(CommandError):
    """A :class:`CommandError` about one field (``field``); lets the scenario loader point at its line."""

    def __init__(self, field: str, message: str):
        super().__init__(message)
        self.field = field


# --------------------------------------------------------------------------- scalar checks
def _number(field: str, value: Any, allowed: str) -> float:
    """A finite real number (bool, str, None, NaN, Inf rejected)."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        raise FieldError(field, f"{field} = {value!r}: not a number (allowed range {allowed})")
    x = float(value)
    if not math.isfinite(x):
        raise FieldError(field, f"{field} = {x}: not a finite number (allowed range {allowed})")
    return x


def _symmetric(field: str, value: Any, limit: float, unit: str) -> float:
    allowed = f"[{-limit:g}, {limit:g}] {unit}"
    x = _number(field, value, allowed)
    if abs(x) > limit:
        raise FieldError(field, f"{field} = {x:g}: out of range (allowed range {allowed})")
    return x


def _interval(field: str, value: Any, lo: float, hi: float, unit: str) -> float:
    allowed = f"[{lo:g}, {hi:g}] {unit}"
    x = _number(field, value, allowed)
    if not lo <= x <= hi:
        raise FieldError(field, f"{field} = {x:g}: out of range (allowed range {allowed})")
    return x


def _count(field: str, value: Any) -> int:
    """A non-negative int64 (seq, t_ns, t_apply_ns)."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral):
        raise FieldError(field, f"{field} = {value!r}: not an integer (allowed range [0, 2^63-1])")
    v = int(value)
    if not 0 <= v <= _INT64_MAX:
        raise FieldError(field, f"{field} = {v}: out of range (allowed range [0, 2^63-1])")
    return v


def _vector3(field: str, value: Any, limit: float, unit: str) -> np.ndarray:
    """Three finite numbers whose Euclidean norm is at most ``limit``."""
    allowed = f"|{field}| in [0, {limit:g}] {unit}"
    if isinstance(value, np.ndarray):
        items = value.tolist() if value.ndim == 1 else [value]
    elif isinstance(value, Sequence) and not isinstance(value, (str, bytes)):
        items = list(value)
    else:
        raise FieldError(field, f"{field} = {value!r}: expected 3 numbers (allowed {allowed})")
    if len(items) != 3:
        raise FieldError(field, f"{field} = {value!r}: expected 3 numbers, got {len(items)} "
                                f"(allowed {allowed})")
    vec = np.array([_number(f"{field}[{i}]", x, allowed) for i, x in enumerate(items)])
    norm = float(np.linalg.norm(vec))
    if norm > limit:
        raise FieldError(field, f"{field} = {vec.tolist()}: norm {norm:g} {unit} out of range "
                                f"(allowed {allowed})")
    return vec


# --------------------------------------------------------------------------- messages
def make_velocity(limits: CommandLimits, vx: Any, vy: Any = 0.0, wz: Any = 0.0,
                  height: Any = None, t_apply_ns: int = 0, seq: int = 0,
                  t_ns: int = 0) -> VelocityCommand:
    """A validated :class:`VelocityCommand`; raises :class:`CommandError` (never clamps).

    ``|vx| <= limits.vx``, ``|vy| <= limits.vy``, ``|wz| <= limits.wz``,
    ``height`` in ``[height_min, height_max]`` (``None`` -> ``limits.default_height``).
    """
    vx_ = _symmetric("vx", vx, limits.vx, "m/s")
    vy_ = _symmetric("vy", vy, limits.vy, "m/s")
    wz_ = _symmetric("wz", wz, limits.wz, "rad/s")
    h = limits.default_height if height is None else height
    h_ = _interval("height", h, limits.height_min, limits.height_max, "m")
    return VelocityCommand(seq=_count("seq", seq), t_ns=_count("t_ns", t_ns),
                           t_apply_ns=_count("t_apply_ns", t_apply_ns),
                           vx=vx_, vy=vy_, wz=wz_, height=h_)


def make_push(limits: CommandLimits, bodies: tuple[str, ...], body: Any, force: Any,
              torque: Any = (0.0, 0.0, 0.0), duration: Any = 0.1, t_apply_ns: int = 0,
              seq: int = 0, t_ns: int = 0) -> Push:
    """A validated :class:`Push`; raises :class:`CommandError` (never clamps).

    ``body`` in ``bodies`` (``MotorSimConfig.push_bodies``), ``|force| <= push_force``,
    ``|torque| <= push_torque`` (Euclidean norms), ``0 < duration <= push_duration``.
    """
    if not isinstance(body, str) or body not in bodies:
        raise FieldError("body", f"body = {body!r}: not a push body; valid bodies: "
                                 f"{', '.join(bodies)}")
    f = _vector3("force", force, limits.push_force, "N")
    tq = _vector3("torque", torque, limits.push_torque, "N m")
    allowed = f"(0, {limits.push_duration:g}] s"
    d = _number("duration", duration, allowed)
    if not 0.0 < d <= limits.push_duration:
        raise FieldError("duration", f"duration = {d:g}: out of range (allowed range {allowed})")
    f.setflags(write=False)
    tq.setflags(write=False)
    return Push(seq=_count("seq", seq), t_ns=_count("t_ns", t_ns),
                t_apply_ns=_count("t_apply_ns", t_apply_ns), body=body, force=f, torque=tq,
                duration_s=d)


# --------------------------------------------------------------------------- scenarios
@dataclass(frozen=True)
class Scenario:
    """A loaded scenario: events are ``(t_s, message)`` with ``message.t_apply_ns == round(t_s * 1e9)``.

    ``seq`` of the messages counts per kind in file order and ``t_ns`` is 0; a player
    re-stamps both when it sends them.
    """

    name: str
    description: str
    duration_s: float
    events: tuple[tuple[float, VelocityCommand | Push], ...]


_TOP_KEYS = ("name", "description", "duration_s", "events")
_VEL_REQUIRED, _VEL_OPTIONAL = ("vx", "vy", "wz"), ("height",)
_PUSH_REQUIRED, _PUSH_OPTIONAL = ("body", "force", "duration"), ("torque",)


def _line(source: str, node: yaml.Node) -> str:
    return f"{source}:{node.start_mark.line + 1}"


def _value(keys: dict, name: str, cls: Any, source: str, path: str) -> Any:
    return build(cls, keys[name][1], source, f"{path}.{name}" if path else name)


def _field_node(keys: dict, err: CommandError, fallback: yaml.Node) -> tuple[str, yaml.Node]:
    field = getattr(err, "field", "")
    base = field.split("[", 1)[0]
    if base in keys:
        return base, keys[base][1]
    return field, fallback


def _event(node: yaml.Node, i: int, source: str, limits: CommandLimits,
           bodies: tuple[str, ...], duration_s: float, prev_at: float | None,
           seqs: dict[str, int]) -> tuple[float, VelocityCommand | Push]:
    path = f"events[{i}]"
    keys = mapping_keys(node, source, path, ("at",), ("velocity", "push"))
    kinds = [k for k in ("velocity", "push") if k in keys]
    if len(kinds) != 1:
        what = "has both" if kinds else "needs exactly one of"
        where = keys["push"][0] if len(kinds) == 2 else node
        raise ConfigError(f"{_line(source, where)}: {path}: {what} velocity and push; "
                          f"an event has exactly one")
    at_node = keys["at"][1]
    at = _value(keys, "at", float, source, path)
    if not 0.0 <= at <= duration_s:
        raise ConfigError(f"{_line(source, at_node)}: {path}.at: {at:g} outside "
                          f"[0, duration_s = {duration_s:g}]")
    if prev_at is not None and at < prev_at:
        raise ConfigError(f"{_line(source, at_node)}: {path}.at: {at:g} is before the previous "
                          f"event at {prev_at:g}; events must be in non-decreasing time order")
    kind = kinds[0]
    kpath = f"{path}.{kind}"
    body_node = keys[kind][1]
    t_apply_ns = round(at * 1e9)
    seq = seqs[kind]
    if kind == "velocity":
        sub = mapping_keys(body_node, source, kpath, _VEL_REQUIRED, _VEL_OPTIONAL)
        vals = {k: _value(sub, k, float, source, kpath) for k in _VEL_REQUIRED}
        height = _value(sub, "height", float, source, kpath) if "height" in sub else None
        try:
            msg: VelocityCommand | Push = make_velocity(limits, height=height,
                                                        t_apply_ns=t_apply_ns, seq=seq, **vals)
        except CommandError as e:
            field, fnode = _field_node(sub, e, body_node)
            raise ConfigError(f"{_line(source, fnode)}: {kpath}.{field}: {e}") from None
    else:
        sub = mapping_keys(body_node, source, kpath, _PUSH_REQUIRED, _PUSH_OPTIONAL)
        body = _value(sub, "body", str, source, kpath)
        force = _value(sub, "force", tuple[float, ...], source, kpath)
        torque = (_value(sub, "torque", tuple[float, ...], source, kpath)
                  if "torque" in sub else (0.0, 0.0, 0.0))
        duration = _value(sub, "duration", float, source, kpath)
        try:
            msg = make_push(limits, bodies, body, force, torque, duration,
                            t_apply_ns=t_apply_ns, seq=seq)
        except CommandError as e:
            field, fnode = _field_node(sub, e, body_node)
            raise ConfigError(f"{_line(source, fnode)}: {kpath}.{field}: {e}") from None
    seqs[kind] += 1
    return at, msg


def parse_scenario(text: str, source: str, limits: CommandLimits,
                   bodies: tuple[str, ...]) -> Scenario:
    """Parse scenario YAML ``text``; ``source`` names it in errors."""
    root = compose(text, source)
    keys = mapping_keys(root, source, "", _TOP_KEYS)
    name = _value(keys, "name", str, source, "")
    if not name.strip():
        raise ConfigError(f"{_line(source, keys['name'][1])}: name: must not be empty")
    description = _value(keys, "description", str, source, "")
    duration_s = _value(keys, "duration_s", float, source, "")
    if duration_s <= 0:
        raise ConfigError(f"{_line(source, keys['duration_s'][1])}: duration_s: {duration_s:g} "
                          f"must be positive")
    ev_node = keys["events"][1]
    if not isinstance(ev_node, yaml.SequenceNode):
        raise ConfigError(f"{_line(source, ev_node)}: events: expected a list of events")
    events = []
    prev: float | None = None
    seqs = {"velocity": 0, "push": 0}
    for i, node in enumerate(ev_node.value):
        at, msg = _event(node, i, source, limits, tuple(bodies), duration_s, prev, seqs)
        events.append((at, msg))
        prev = at
    return Scenario(name=name, description=description, duration_s=duration_s,
                    events=tuple(events))


def load_scenario(path: str | Path, limits: CommandLimits, bodies: tuple[str, ...]) -> Scenario:
    """Load a scenario file strictly; :class:`ConfigError` names file, line and key."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as e:
        raise ConfigError(f"{p}: cannot read: {e.strerror}") from None
    return parse_scenario(text, str(p), limits, bodies)
