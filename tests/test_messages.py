"""Wire messages: exact round trips, strict validation and fuzzing of every decoder.

The fuzz property, checked on every generated input: each decoder in ``DECODERS`` and
``decode`` either returns a message of the right class or raises ``MessageError``, never
anything else. All hypothesis tests are derandomized (same examples on every run).
"""
from __future__ import annotations

import dataclasses
import math
import struct

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from shared.errors import MessageError
from shared.messages import (
    DECODERS, MESSAGE_TYPES, SCHEMA_VERSION, Control, Diag, Plan, Push, Setpoint, State,
    VelocityCommand, decode)
from shared.robot.layout import NC, NJ, NQ, NV, POSITION_LOWER, POSITION_UPPER, TORQUE_LIMIT

MIB = 1 << 20
MAX_KNOTS = 256          # documented bound of a free array dimension (knots)
INT64_MAX = (1 << 63) - 1
KINDS = sorted(MESSAGE_TYPES)


def fuzz(n):
    """Reproducible hypothesis settings with an explicit example count."""
    return settings(max_examples=n, deadline=None, derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                           HealthCheck.filter_too_much])


# --------------------------------------------------------------------------- realistic messages
def _uint63(rng):
    return int(rng.integers(0, INT64_MAX, endpoint=True))


def _name(rng, lo=1, hi=12):
    letters = np.array(list("abcdefghijklmnopqrstuvwxyz_0123456789"))
    return "".join(rng.choice(letters, size=int(rng.integers(lo, hi + 1))))


def _sprinkle(rng, a):
    """Put awkward but finite values (signed zero, subnormal, extremes) into some entries."""
    a = np.array(a, dtype=np.float64)
    if rng.random() < 0.5:
        flat = a.reshape(-1)
        edge = np.array([-0.0, 5e-324, -5e-324, 1.7976931348623157e308, -2.2250738585072014e-308])
        idx = rng.integers(0, flat.size, size=min(3, flat.size))
        flat[idx] = rng.choice(edge, size=idx.size)
    return a


def _float_dict(rng, names):
    keep = [n for n in names if rng.random() < 0.8]
    return {n: float(rng.normal(scale=10.0)) for n in keep}


def make_state(rng):
    quat = rng.normal(size=4)
    quat /= np.linalg.norm(quat)
    q = np.concatenate([[rng.uniform(-5, 5), rng.uniform(-5, 5), rng.uniform(0.3, 0.8)], quat,
                        rng.uniform(POSITION_LOWER, POSITION_UPPER)])
    return State(seq=_uint63(rng), t_ns=_uint63(rng), q=q,
                 v=_sprinkle(rng, rng.normal(scale=2.0, size=NV)), fell=bool(rng.integers(2)))


def make_plan(rng, k=None):
    k = int(rng.integers(2, 41)) if k is None else k
    knots = np.concatenate([[0.0], np.cumsum(rng.uniform(0.005, 0.05, size=k - 1))])
    q = np.hstack([rng.normal(scale=[1, 1, 0.1], size=(k, 3)) + [0, 0, 0.6],
                   rng.uniform(-0.3, 0.3, size=(k, 3)),
                   rng.uniform(POSITION_LOWER, POSITION_UPPER, size=(k, NJ))])
    kt = int(rng.integers(1, k + 1))
    forces = rng.normal(scale=20.0, size=(k - 1, NC, 3))
    forces[..., 2] = np.abs(forces[..., 2]) * 3
    return Plan(seq=_uint63(rng), t_ns=_uint63(rng), mode=str(rng.choice(["static", "nmpc"])),
                backend=str(rng.choice(["osqp", "qpoases", _name(rng)])), knots_s=knots, q=q,
                v=_sprinkle(rng, rng.normal(size=(k, NV))),
                tau=rng.uniform(-TORQUE_LIMIT, TORQUE_LIMIT, size=(kt, NJ)),
                forces=forces, contact=rng.integers(0, 2, size=(k - 1, NC)).astype(float),
                timing_ms=_float_dict(rng, ["qp_data", "qp_step", "line_search", "total"]),
                residuals=_float_dict(rng, ["primal", "dual"]),
                margins=_float_dict(rng, ["friction", "joint_limits", "collision"]))


def make_setpoint(rng):
    plan_seq = -1 if rng.random() < 0.2 else _uint63(rng)
    kp = rng.uniform(0, 100, size=NJ)
    kp[rng.random(NJ) < 0.2] = 0.0
    return Setpoint(seq=_uint63(rng), t_ns=_uint63(rng), plan_seq=plan_seq,
                    fallback=plan_seq == -1,
                    q_des=_sprinkle(rng, rng.uniform(POSITION_LOWER, POSITION_UPPER)),
                    qd_des=rng.normal(size=NJ), tau_ff=_sprinkle(rng, rng.normal(scale=20, size=NJ)),
                    kp=kp, kd=rng.uniform(0, 5, size=NJ),
                    ahead=rng.normal(size=(int(rng.integers(1, 12)), 3, NJ)), step_ns=1_000_000)


def make_velocity(rng):
    return VelocityCommand(seq=_uint63(rng), t_ns=_uint63(rng),
                           t_apply_ns=0 if rng.random() < 0.3 else _uint63(rng),
                           vx=float(rng.uniform(-1.5, 1.5)), vy=float(rng.uniform(-0.8, 0.8)),
                           wz=float(rng.uniform(-2, 2)), height=float(rng.uniform(0.45, 0.7)))


def make_push(rng):
    return Push(seq=_uint63(rng), t_ns=_uint63(rng),
                t_apply_ns=0 if rng.random() < 0.3 else _uint63(rng),
                body=str(rng.choice(["base", "left_foot", "right_foot", "left_lower_arm"])),
                force=_sprinkle(rng, rng.normal(scale=100, size=3)),
                torque=rng.normal(scale=10, size=3), duration_s=float(rng.uniform(0.001, 2.0)))


def make_control(rng):
    return Control(seq=_uint63(rng), t_ns=_uint63(rng), action=str(rng.choice(["start", "stop"])),
                   duration_s=0.0 if rng.random() < 0.3 else float(rng.uniform(0.1, 60)))


def make_diag(rng):
    values = {}
    for _ in range(int(rng.integers(0, 12))):
        r = rng.random()
        if r < 0.25:
            x = bool(rng.integers(2))
        elif r < 0.5:
            x = int(rng.integers(-(1 << 63), INT64_MAX, endpoint=True))
        elif r < 0.75:
            x = float(rng.normal(scale=1e3))
        else:
            x = _name(rng, 0, 40)
        values[_name(rng)] = x
    return Diag(seq=_uint63(rng), t_ns=_uint63(rng),
                service=str(rng.choice(["planner", "interpolator", "motor_sim", "recorder"])),
                values=values)


MAKERS = {"state": make_state, "plan": make_plan, "setpoint": make_setpoint,
          "cmd_velocity": make_velocity, "cmd_push": make_push, "control": make_control,
          "diag": make_diag}


def make(kind, seed):
    return MAKERS[kind](np.random.default_rng(seed))


def wire(cls, name):
    """Wire key of a dataclass field (a field named like an envelope key travels renamed)."""
    return cls.WIRE.get(name, name)


def body_of(msg):
    return msgpack.unpackb(msg.encode(), raw=False)


def pack(body):
    return msgpack.packb(body, use_bin_type=True)


def field_types(cls):
    return {f.name: f.type for f in dataclasses.fields(cls)}


# --------------------------------------------------------------------------- comparisons
def _bits(x):
    return struct.pack("<d", x)


def assert_same(a, b):
    """Every field equal: exact type, floats and arrays bitwise."""
    assert type(a) is type(b)
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            assert isinstance(y, np.ndarray), f.name
            assert y.dtype == np.float64 and y.shape == x.shape, f.name
            assert y.tobytes() == np.ascontiguousarray(x, dtype="<f8").tobytes(), f.name
        elif isinstance(x, dict):
            assert list(y) == list(x), f.name
            for k in x:
                assert type(y[k]) is type(x[k]), (f.name, k)
                if isinstance(x[k], float):
                    assert _bits(y[k]) == _bits(x[k]), (f.name, k)
                else:
                    assert y[k] == x[k], (f.name, k)
        elif isinstance(x, float):
            assert type(y) is float and _bits(y) == _bits(x), f.name
        else:
            assert type(y) is type(x) and y == x, f.name


def decode_all(data):
    """The fuzz property. Returns the decoded message, or None if every decoder rejected."""
    accepted = []
    for kind, dec in DECODERS.items():
        try:
            msg = dec(data)
        except MessageError:
            continue
        assert type(msg) is MESSAGE_TYPES[kind]
        accepted.append(msg)
    try:
        msg = decode(data)
    except MessageError:
        assert accepted == []
        return None
    assert len(accepted) == 1
    assert type(msg) is MESSAGE_TYPES[msgpack.unpackb(bytes(data), raw=False)["kind"]]
    assert_same(accepted[0], msg)
    assert_same(type(msg).decode(msg.encode()), msg)
    return msg


def assert_rejected(data, *needles, kind=None):
    """Every decoder raises MessageError; the errors of ``decode`` and of ``kind``'s own decoder
    contain every needle."""
    for k, dec in DECODERS.items():
        with pytest.raises(MessageError) as ei:
            dec(data)
        if k == kind:
            for n in needles:
                assert n in str(ei.value), (n, str(ei.value))
    with pytest.raises(MessageError) as ei:
        decode(data)
    for n in needles:
        assert n in str(ei.value), (n, str(ei.value))


# --------------------------------------------------------------------------- round trips
@pytest.mark.parametrize("kind", KINDS)
@fuzz(100)
@given(seed=st.integers(0, 2**32 - 1))
def test_round_trip_every_message_type_exact(kind, seed):
    msg = make(kind, seed)
    data = msg.encode()
    assert isinstance(data, bytes)
    for out in (type(msg).decode(data), DECODERS[kind](data), decode(data)):
        assert_same(msg, out)


@pytest.mark.parametrize("kind", KINDS)
def test_decoded_arrays_are_read_only_float64(kind):
    msg = decode(make(kind, 7).encode())
    arrays = [getattr(msg, f.name) for f in dataclasses.fields(msg)
              if isinstance(getattr(msg, f.name), np.ndarray)]
    for a in arrays:
        assert a.dtype == np.float64 and not a.flags.writeable
        with pytest.raises(ValueError):
            a[(0,) * a.ndim] = 1.0


def test_plan_round_trip_at_knot_limit():
    plan = make_plan(np.random.default_rng(3), k=MAX_KNOTS)
    assert_same(plan, decode(plan.encode()))


# --------------------------------------------------------------------------- fuzz strategies
ALL_KEYS = sorted({"v", "kind", "dtype", "shape", "data"}
                  | {wire(c, n) for c in MESSAGE_TYPES.values() for n in c.SPEC})
SPECIAL = st.sampled_from(ALL_KEYS + KINDS + ["<f8", "<f4", "static", "nmpc", "start", "stop", ""])
PLAIN_LEAF = (st.none() | st.booleans() | st.integers(-(1 << 63), (1 << 64) - 1)
              | st.floats() | st.text(max_size=16) | st.binary(max_size=48) | SPECIAL)
LEAF = (PLAIN_LEAF | st.builds(msgpack.ExtType, st.integers(0, 127), st.binary(max_size=8))
        | st.builds(msgpack.Timestamp, st.integers(0, 2**33), st.integers(0, 999_999_999)))
KEY = st.text(max_size=8) | st.binary(max_size=4) | SPECIAL


def _nest(leaf, max_leaves=10):
    return st.recursive(leaf, lambda ch: st.lists(ch, max_size=5) | st.dictionaries(KEY, ch, max_size=5),
                        max_leaves=max_leaves)


VALUE = _nest(LEAF)              # any msgpack value, ext types included
PLAIN_VALUE = _nest(PLAIN_LEAF)  # without ext types (which fail at parsing, whatever their place)
SMALL_VALUE = _nest(LEAF, 4)     # cheaper to draw, for maps with many fields
DIM = st.integers(-3, 300) | st.sampled_from([2**31, 2**62, INT64_MAX, 2**63, 2**64 - 1, -(2**63)])


@st.composite
def array_like(draw):
    dims = draw(st.lists(DIM, max_size=4))
    n = math.prod(dims) if all(0 <= d <= 64 for d in dims) else 0
    data = draw(st.just(b"\x00" * (8 * n)) | st.binary(max_size=64))
    m = {"dtype": draw(st.just("<f8") | SMALL_VALUE), "shape": draw(st.just(dims) | SMALL_VALUE),
         "data": data}
    if draw(st.booleans()):
        del m[draw(st.sampled_from(sorted(m)))]
    return m


@st.composite
def message_like(draw):
    """A valid message body with some keys deleted, some values replaced by random ones and
    maybe extra keys (the choices come from a seeded generator: fewer, cheaper draws)."""
    kind = draw(st.sampled_from(KINDS))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    body = body_of(MAKERS[kind](rng))
    for key in list(body):
        r = rng.random() * (4 if key in ("v", "kind") else 1)
        if r < 0.1:
            del body[key]
        elif r < 0.3:
            body[key] = draw(array_like() | SMALL_VALUE)
    if rng.random() < 0.2:
        body[draw(KEY)] = draw(SMALL_VALUE)
    return body


# --------------------------------------------------------------------------- fuzzing
@fuzz(4000)
@given(data=st.binary(max_size=200)
       | st.tuples(st.sampled_from([b"\x8f", b"\x85", b"\xde\x00\x08", b"\xdf\x00\x00\x00\x06",
                                    b"\x82\xa1v\x01\xa4kind"]), st.binary(max_size=200)).map(b"".join))
def test_fuzz_random_bytes(data):
    decode_all(data)


@fuzz(1000)
@given(value=VALUE, single=st.booleans())
def test_fuzz_random_msgpack_values(value, single):
    try:
        data = msgpack.packb(value, use_bin_type=True, use_single_float=single)
    except OverflowError:        # a float beyond float32 range: pack it as float64
        data = msgpack.packb(value, use_bin_type=True)
    decode_all(data)
    if not isinstance(value, dict):   # rejected at the envelope (ext types anywhere: unparsable)
        with pytest.raises(MessageError,
                           match="^(expected a msgpack map|not a valid msgpack message)"):
            decode(data)


@fuzz(800)
@given(body=message_like(), bytearray_input=st.booleans())
def test_fuzz_message_shaped_maps(body, bytearray_input):
    data = pack(body)
    decode_all(bytearray(data) if bytearray_input else data)


@fuzz(1500)
@given(kind=st.sampled_from(KINDS), seed=st.integers(0, 2**32 - 1),
       op=st.sampled_from(["flip", "truncate", "insert", "delete", "splice"]), data=st.data())
def test_fuzz_valid_messages_byte_mutations(kind, seed, op, data):
    raw = bytearray(make(kind, seed).encode())
    pos = data.draw(st.integers(0, len(raw) - 1))
    if op == "flip":
        for p in data.draw(st.lists(st.integers(0, len(raw) - 1), min_size=1, max_size=8)):
            raw[p] ^= data.draw(st.integers(1, 255))
    elif op == "truncate":
        del raw[pos:]
    elif op == "insert":
        raw[pos:pos] = data.draw(st.binary(min_size=1, max_size=16))
    elif op == "delete":
        del raw[pos:pos + data.draw(st.integers(1, 64))]
    else:
        other = make(data.draw(st.sampled_from(KINDS)), seed + 1).encode()
        raw[pos:] = other[data.draw(st.integers(0, len(other) - 1)):]
    out = decode_all(bytes(raw))
    if op == "truncate":
        assert out is None


@fuzz(1000)
@given(kind=st.sampled_from(KINDS), seed=st.integers(0, 2**32 - 1), data=st.data())
def test_fuzz_field_replaced_by_random_value(kind, seed, data):
    body = body_of(make(kind, seed))
    key = data.draw(st.sampled_from(sorted(body)))
    body[key] = data.draw(VALUE | array_like())
    decode_all(pack(body))


ARRAY_FIELDS = [(k, f.name) for k in KINDS for f in dataclasses.fields(MESSAGE_TYPES[k])
                if f.type == "np.ndarray"]


@fuzz(1000)
@given(target=st.sampled_from(ARRAY_FIELDS), seed=st.integers(0, 2**32 - 1),
       op=st.sampled_from(["dtype", "shape", "shape_resized", "data", "keys", "huge"]),
       data=st.data())
def test_fuzz_array_mutations(target, seed, op, data):
    kind, name = target
    cls = MESSAGE_TYPES[kind]
    body = body_of(make(kind, seed))
    arr = body[wire(cls, name)]
    shape0, nbytes0 = list(arr["shape"]), len(arr["data"])
    must_reject = False
    if op == "dtype":
        arr["dtype"] = data.draw(st.sampled_from(
            ["<f4", ">f8", "f8", "=f8", "<i8", "float64", "d", "<F8", "<f8 ", "", "<f8"]) | VALUE)
        must_reject = not (type(arr["dtype"]) is str and arr["dtype"] == "<f8")
    elif op in ("shape", "shape_resized", "huge"):
        if op == "huge":
            shp = list(shape0)
            shp[data.draw(st.integers(0, len(shp) - 1))] = data.draw(st.sampled_from(
                [MAX_KNOTS + 1, 1000, 2**31, 2**32, 2**62, INT64_MAX, 2**63, 2**64 - 1]))
            must_reject = True
        else:
            shp = data.draw(st.lists(DIM, min_size=len(shape0), max_size=len(shape0))
                            | st.lists(DIM, max_size=4))
        arr["shape"] = shp
        n = math.prod(shp) if all(0 <= d <= 4096 for d in shp) else None
        if op != "shape" and n is not None and 8 * n <= MIB // 2:
            arr["data"] = bytes(8 * n)
        free_first = kind == "plan"   # only plan arrays have a free (knot) dimension
        must_reject = must_reject or (
            len(shp) != len(shape0) or any(d < 0 or d > MAX_KNOTS for d in shp)
            or any(d != d0 for i, (d, d0) in enumerate(zip(shp, shape0)) if i or not free_first)
            or 8 * math.prod(shp) != len(arr["data"]))
    elif op == "data":
        arr["data"] = data.draw(st.binary(max_size=nbytes0 + 16)
                                | st.just(arr["data"][:-data.draw(st.integers(1, 8))])
                                | st.just(arr["data"] + bytes(data.draw(st.integers(1, 8)))))
        must_reject = len(arr["data"]) != nbytes0
    else:
        change = data.draw(st.sampled_from(["drop", "add", "list", "rename"]))
        if change == "drop":
            del arr[data.draw(st.sampled_from(sorted(arr)))]
        elif change == "add":
            arr[data.draw(st.sampled_from(["order", "strides", "Data", "v"]))] = data.draw(VALUE)
        elif change == "list":
            body[wire(cls, name)] = [arr["dtype"], arr["shape"], arr["data"]]
        else:
            arr["bytes"] = arr.pop("data")
        must_reject = True
    out = decode_all(pack(body))
    if must_reject:
        assert out is None


def _nonfinite_from_bits(bits):
    return struct.unpack("<d", struct.pack("<Q", bits))[0]


NONFINITE_BITS = st.sampled_from([0x7FF8000000000000, 0xFFF8000000000000, 0x7FF0000000000000,
                                  0xFFF0000000000000, 0x7FF0000000000001, 0x7FFFFFFFFFFFFFFF]) | \
    st.builds(lambda s, m: (s << 63) | (0x7FF << 52) | m, st.integers(0, 1), st.integers(0, 2**52 - 1))
FLOAT_KINDS = [k for k in KINDS
               if any(t in ("np.ndarray", "float", "dict") for t in field_types(MESSAGE_TYPES[k]).values())]


@fuzz(1000)
@given(kind=st.sampled_from(FLOAT_KINDS), seed=st.integers(0, 2**32 - 1), bits=NONFINITE_BITS,
       data=st.data())
def test_fuzz_nan_inf_inserted_is_rejected(kind, seed, bits, data):
    cls = MESSAGE_TYPES[kind]
    body = body_of(make(kind, seed))
    targets = [n for n, t in field_types(cls).items() if t in ("np.ndarray", "float", "dict")]
    name = data.draw(st.sampled_from(targets))
    val = body[wire(cls, name)]
    if field_types(cls)[name] == "np.ndarray":
        raw = bytearray(val["data"])
        i = data.draw(st.integers(0, len(raw) // 8 - 1))
        raw[8 * i:8 * i + 8] = struct.pack("<Q", bits)
        val["data"] = bytes(raw)
    elif field_types(cls)[name] == "float":
        body[wire(cls, name)] = _nonfinite_from_bits(bits)
    else:
        floats = [k for k, x in val.items() if isinstance(x, float)]
        key = data.draw(st.sampled_from(floats)) if floats and data.draw(st.booleans()) else "nonfinite"
        val[key] = _nonfinite_from_bits(bits)
    assert not math.isfinite(_nonfinite_from_bits(bits))
    assert_rejected(pack(body), repr(name) if field_types(cls)[name] != "dict" else name, kind=kind)


@fuzz(1000)
@given(kind=st.sampled_from(KINDS), seed=st.integers(0, 2**32 - 1),
       op=st.sampled_from(["v", "no_v", "kind", "no_kind", "extra", "missing"]), data=st.data())
def test_fuzz_envelope_and_key_mutations(kind, seed, op, data):
    cls = MESSAGE_TYPES[kind]
    body = body_of(make(kind, seed))
    needle = None
    valid = False
    if op == "v":
        body["v"] = data.draw(PLAIN_VALUE | st.integers(-5, 5) | st.just(1.0) | st.just(True))
        valid = type(body["v"]) is int and body["v"] == SCHEMA_VERSION
        needle = "schema version"
    elif op == "no_v":
        del body["v"]
        needle = "schema version None"
    elif op == "kind":
        body["kind"] = data.draw(st.sampled_from(KINDS) | st.text(max_size=12) | PLAIN_VALUE)
        valid = type(body["kind"]) is str and body["kind"] == kind
    elif op == "no_kind":
        del body["kind"]
    elif op == "extra":
        key = data.draw((st.text(max_size=12) | st.binary(max_size=6) | SPECIAL)
                        .filter(lambda k: k not in body))
        body[key] = data.draw(PLAIN_VALUE)
        needle = repr(str(key))
    else:
        key = data.draw(st.sampled_from(sorted(set(body) - {"v", "kind"})))
        del body[key]
        needle = repr(key)
        valid = key in cls.OPTIONAL           # added later; a version-1 sender may omit it
        if kind == "setpoint" and key in ("ahead", "step_ns"):   # ... both together (no window)
            body.pop("step_ns" if key == "ahead" else "ahead")
    out = decode_all(pack(body))
    if valid:
        assert type(out) is cls
    else:
        assert out is None
        assert_rejected(pack(body), *([needle] if needle else []), kind=kind)


# --------------------------------------------------------------------------- deterministic mutations
@pytest.mark.parametrize("msg", [make_state(np.random.default_rng(1)),
                                 make_plan(np.random.default_rng(2), k=5)], ids=["state", "plan"])
def test_truncation_at_every_length_rejected(msg):
    data = msg.encode()
    assert_same(decode(data), msg)
    for n in range(len(data)):
        for dec in (*DECODERS.values(), decode):
            with pytest.raises(MessageError):
                dec(data[:n])


WRONG = {
    "int": [1.0, 1.5, "1", True, None, [1], {"a": 1}, b"\x01"],
    "float": ["1.0", True, False, None, [1.0], {"x": 1.0}, b"1"],
    "bool": [1, 0, 1.0, "true", None, [True]],
    "str": [1, 1.0, True, None, b"osqp", ["osqp"], {"a": "b"}],
    "np.ndarray": [1.0, "x", None, [0.0] * 25, bytes(200), {"dtype": "<f8", "shape": [25]},
                   {"dtype": "<f8", "shape": [25], "data": [0.0] * 25}],
    "dict": [[], "x", 1, None, [["a", 1.0]], {"a": None}, {"a": [1.0]}, {"a": b"x"}],
}


@pytest.mark.parametrize("kind", KINDS)
def test_wrong_type_per_field_rejected_naming_field(kind):
    cls = MESSAGE_TYPES[kind]
    for name, typ in field_types(cls).items():
        for bad in WRONG[typ]:
            body = body_of(make(kind, 11))
            body[wire(cls, name)] = bad
            assert_rejected(pack(body), repr(name) if typ != "dict" else name, kind=kind)


@pytest.mark.parametrize("kind", KINDS)
def test_int_fields_out_of_range_rejected(kind):
    cls = MESSAGE_TYPES[kind]
    for name, typ in field_types(cls).items():
        if typ != "int":
            continue
        for bad in (-2, -(1 << 63), 1 << 63, (1 << 64) - 1):
            body = body_of(make(kind, 5))
            body[wire(cls, name)] = bad
            assert_rejected(pack(body), f"field {name!r}", kind=kind)


@pytest.mark.parametrize("target", ARRAY_FIELDS, ids=[f"{k}.{n}" for k, n in ARRAY_FIELDS])
def test_wrong_dtype_and_shape_rejected(target):
    kind, name = target
    cls = MESSAGE_TYPES[kind]
    rng = np.random.default_rng(13)
    good = MAKERS[kind](rng)
    if kind == "plan":   # fixed sizes, tau on every knot: any change of a row count is invalid
        good = make_plan(rng, k=10)
        good = dataclasses.replace(good, tau=np.resize(good.tau, (10, NJ)))
    for dtype in ("<f4", ">f8", "f8", "float64", "<i8", b"<f8", None):
        body = body_of(good)
        body[wire(cls, name)]["dtype"] = dtype
        if dtype == "<f4":   # same byte count as a correct '<f4' array, still refused
            a = body[wire(cls, name)]
            a["data"] = a["data"][:len(a["data"]) // 2]
        assert_rejected(pack(body), repr(name), "dtype", kind=kind)
    for reshape in (lambda s: s + [1], lambda s: s[:-1], lambda s: [s[0] + 1] + s[1:],
                    lambda s: s[::-1] if len(s) > 1 else [s[0] * 2], lambda s: [float(d) for d in s],
                    lambda s: [True] * len(s)):
        body = body_of(good)
        a = body[wire(cls, name)]
        old = list(a["shape"])
        a["shape"] = reshape(old)
        if all(type(d) is int for d in a["shape"]):
            a["data"] = bytes(8 * math.prod(a["shape"]))
        # a plan's first (knot) dimension is free: changing only it breaks the row counts
        first_only = (len(a["shape"]) == len(old) and a["shape"][1:] == old[1:]
                      and all(type(d) is int for d in a["shape"]))
        if (kind, name) == ("setpoint", "ahead") and first_only:   # a window of any length is valid
            assert Setpoint.decode(pack(body)).ahead.shape[0] == a["shape"][0]
            continue
        assert_rejected(pack(body), "plan:" if kind == "plan" and first_only else repr(name),
                        kind=kind)


def test_huge_declared_array_rejected():
    """A declared shape beyond the limits is refused (never allocated), with or without data."""
    for dims in ([MAX_KNOTS + 1], [2**31], [2**62], [2**63], [2**64 - 1]):
        body = body_of(make_state(np.random.default_rng(0)))
        body["q"]["shape"] = dims
        assert_rejected(pack(body), "'q'", kind="state")
    plan = make_plan(np.random.default_rng(4), k=8)
    for dims in ([MAX_KNOTS + 1], [10**6], [2**62], [2**64 - 1]):
        body = body_of(plan)
        body["knots_s"]["shape"] = dims
        assert_rejected(pack(body), "'knots_s'", str(dims[0]), kind="plan")
        body = body_of(plan)
        body["tau"]["shape"] = [dims[0], NJ]
        assert_rejected(pack(body), "'tau'", str(dims[0]), kind="plan")


def test_plan_above_knot_limit_rejected():
    ok = make_plan(np.random.default_rng(5), k=MAX_KNOTS)
    decode(ok.encode())
    big = make_plan(np.random.default_rng(5), k=MAX_KNOTS + 1)
    assert len(big.encode()) < MIB
    assert_rejected(big.encode(), "'knots_s'", f"dimension {MAX_KNOTS + 1}", kind="plan")


def test_input_over_1_mib_rejected_before_parsing():
    body = body_of(make_state(np.random.default_rng(0)))
    body["padding"] = bytes(MIB)
    big = pack(body)
    assert len(big) > MIB
    assert_rejected(big, "exceeds", kind="state")
    assert_rejected(bytearray(big), "exceeds", kind="state")
    # an int64 memoryview is sized in bytes, not in elements
    view = memoryview(np.zeros(MIB // 8 + 1, dtype=np.int64))
    assert len(view) < MIB < view.nbytes
    assert_rejected(view, "exceeds")
    # 0xc1 is never valid msgpack: 1 MiB of it reaches the parser, one more byte does not
    junk = b"\xc1" * MIB
    assert_rejected(junk, "not a valid msgpack")
    assert_rejected(junk + b"\xc1", "exceeds")


def _map(items):
    """Raw msgpack map from (str key, already packed value) pairs."""
    n = len(items)
    head = bytes([0x80 | n]) if n < 16 else b"\xde" + n.to_bytes(2, "big")
    return head + b"".join(msgpack.packb(k) + v for k, v in items)


@pytest.mark.parametrize("depth", [50, 600, 1000])
def test_deeply_nested_values_rejected(depth):
    nested = b"\x91" * depth + b"\xc0"          # [[[ ... [nil] ... ]]]
    state = body_of(make_state(np.random.default_rng(0)))
    diag = body_of(make_diag(np.random.default_rng(0)))

    def with_field(body, key, raw):
        return _map([(k, raw if k == key else msgpack.packb(x, use_bin_type=True))
                     for k, x in body.items()])

    def in_array(body, key, sub):
        arr = body[key]
        raw_arr = _map([(k, nested if k == sub else msgpack.packb(x, use_bin_type=True))
                        for k, x in arr.items()])
        return with_field(body, key, raw_arr)

    cases = [nested, with_field(state, "v", nested), with_field(state, "kind", nested),
             in_array(state, "q", "dtype"), in_array(state, "q", "shape"),
             in_array(state, "vel", "data"), with_field(diag, "values", _map([("x", nested)])),
             with_field(diag, "service", nested),
             _map([(k, msgpack.packb(x, use_bin_type=True)) for k, x in state.items()]
                  + [("extra", nested)])]
    for data in cases:
        assert decode_all(data) is None
        for dec in (*DECODERS.values(), decode):
            with pytest.raises(MessageError) as ei:
                dec(data)
            assert len(str(ei.value)) < 2000


# --------------------------------------------------------------------------- specific checks
def test_nan_in_state_q_rejected():
    state = make_state(np.random.default_rng(21))
    for i in range(NQ):
        for bad in (math.nan, math.inf, -math.inf):
            q = state.q.copy()
            q[i] = bad
            assert_rejected(dataclasses.replace(state, q=q).encode(), "'q'", "NaN or Inf",
                            kind="state")


def test_non_unit_quaternion_rejected():
    state = make_state(np.random.default_rng(22))
    for scale in (0.0, 0.5, 1 - 1e-4, 1 + 1e-4, 2.0):
        q = state.q.copy()
        q[3:7] *= scale
        assert_rejected(dataclasses.replace(state, q=q).encode(), "quaternion", kind="state")
    q = state.q.copy()
    q[3:7] = [1.0, 0.0, 0.0, 0.0]
    assert decode(dataclasses.replace(state, q=q).encode()).q[3] == 1.0


def test_plan_decreasing_knots_rejected():
    plan = make_plan(np.random.default_rng(23), k=10)
    k = plan.knots_s.copy()
    k[4], k[5] = k[5], k[4]
    bad = [k, plan.knots_s[::-1].copy() - plan.knots_s[-1], plan.knots_s + 0.01]
    rep = plan.knots_s.copy()
    rep[6] = rep[5]                              # repeated knot: not strictly increasing
    bad.append(rep)
    for knots in bad:
        assert_rejected(dataclasses.replace(plan, knots_s=knots).encode(), "knots_s", kind="plan")


def test_plan_row_counts_inconsistent_rejected():
    plan = make_plan(np.random.default_rng(24), k=10)
    k = plan.knots_s.shape[0]

    def rows(a, n):
        return np.resize(a, (n,) + a.shape[1:])

    cases = {"q": [k - 1, k + 1], "v": [k - 1, k + 1], "tau": [0, k + 1],
             "forces": [k - 2, k], "contact": [k - 2, k]}
    for name, counts in cases.items():
        for n in counts:
            bad = dataclasses.replace(plan, **{name: rows(getattr(plan, name), n)})
            assert_rejected(bad.encode(), "plan:", kind="plan")
    one = dataclasses.replace(plan, knots_s=np.zeros(1), q=plan.q[:1], v=plan.v[:1],
                              tau=plan.tau[:1], forces=plan.forces[:0], contact=plan.contact[:0])
    assert_rejected(one.encode(), "at least 2 knots", kind="plan")
    for kt in (1, k):   # tau may cover 1..K knots
        assert decode(dataclasses.replace(plan, tau=rows(plan.tau, kt)).encode()).tau.shape == (kt, NJ)


def test_setpoint_negative_gains_rejected():
    sp = make_setpoint(np.random.default_rng(25))
    for name in ("kp", "kd"):
        for i in (0, NJ - 1):
            g = getattr(sp, name).copy()
            g[i] = -1e-9
            assert_rejected(dataclasses.replace(sp, **{name: g}).encode(), "gains", kind="setpoint")
    zero = dataclasses.replace(sp, kp=np.zeros(NJ), kd=np.zeros(NJ))
    assert_same(decode(zero.encode()), zero)


def test_choice_and_range_checks_rejected():
    rng = np.random.default_rng(26)
    assert_rejected(dataclasses.replace(make_plan(rng), mode="walk").encode(), "'walk'", "nmpc",
                    kind="plan")
    assert_rejected(dataclasses.replace(make_control(rng), action="pause").encode(), "'pause'",
                    "start", "stop", kind="control")
    for d in (0.0, -1.0):
        assert_rejected(dataclasses.replace(make_push(rng), duration_s=d).encode(), "duration_s",
                        kind="cmd_push")
    assert_rejected(dataclasses.replace(make_push(rng), body="x" * 257).encode(), "'body'",
                    kind="cmd_push")


def test_version_mismatch_error_names_versions():
    for v in (0, 2, 7, -1):
        body = body_of(make_velocity(np.random.default_rng(27)))
        body["v"] = v
        assert_rejected(pack(body), f"schema version {v}", f"version {SCHEMA_VERSION}",
                        kind="cmd_velocity")


def test_unknown_kind_names_valid_kinds():
    body = body_of(make_control(np.random.default_rng(28)))
    body["kind"] = "teleport"
    with pytest.raises(MessageError) as ei:
        decode(pack(body))
    assert "'teleport'" in str(ei.value)
    for kind in KINDS:
        assert repr(kind) in str(ei.value)
    with pytest.raises(MessageError) as ei:
        Control.decode(pack(body))
    assert "'teleport'" in str(ei.value) and "'control'" in str(ei.value)


def test_message_of_one_kind_rejected_by_other_decoders():
    for kind in KINDS:
        data = make(kind, 29).encode()
        for other, dec in DECODERS.items():
            if other != kind:
                with pytest.raises(MessageError, match="kind"):
                    dec(data)


# --------------------------------------------------------------------------- plan start time (added field)
def test_plan_start_time_round_trips_and_defaults_to_t0():
    rng = np.random.default_rng(7)
    plan = make_plan(rng, k=5)
    assert plan.t_start_ns == plan.t_ns                      # not given: the plan starts at t0
    later = dataclasses.replace(plan, t_ns=1_000_000, t_start_ns=31_000_000)
    back = Plan.decode(later.encode())
    assert back.t_ns == 1_000_000 and back.t_start_ns == 31_000_000


def test_plan_without_start_time_from_an_older_sender_decodes_with_start_at_t0():
    body = body_of(dataclasses.replace(make_plan(np.random.default_rng(8), k=4), t_ns=5_000_000))
    del body["t_start_ns"]
    out = Plan.decode(pack(body))
    assert out.t_start_ns == 5_000_000


def test_plan_starting_before_its_state_is_rejected():
    plan = dataclasses.replace(make_plan(np.random.default_rng(9), k=4), t_ns=5_000_000, t_start_ns=7_000_000)
    body = body_of(plan)
    body["t_start_ns"] = 4_000_000
    assert_rejected(pack(body), "t_start_ns", kind="plan")


def test_setpoint_window_needs_step_ns_exactly_when_it_has_ticks_ahead():
    rng = np.random.default_rng(3)
    sp = dataclasses.replace(make_setpoint(rng), ahead=rng.normal(size=(3, 3, NJ)))
    assert sp.ticks == 4 and sp.end_ns == sp.t_ns + 3 * sp.step_ns
    body = body_of(sp)
    body["step_ns"] = 0
    assert_rejected(pack(body), "step_ns", kind="setpoint")
    one = dataclasses.replace(sp, ahead=np.zeros((0, 3, NJ)), step_ns=0)
    body = body_of(one)
    body["step_ns"] = 1_000_000
    assert_rejected(pack(body), "step_ns", kind="setpoint")
    # the tick lookup: the first setpoint at t_ns, ahead[j] at t_ns + (j + 1) step_ns, none elsewhere
    assert sp.at(sp.t_ns)[0] is sp.q_des
    np.testing.assert_array_equal(sp.at(sp.t_ns + 2 * sp.step_ns)[1], sp.ahead[1, 1])
    assert sp.at(sp.end_ns) is not None and sp.at(sp.end_ns + sp.step_ns) is None
    assert sp.at(sp.t_ns - sp.step_ns) is None and sp.at(sp.t_ns + sp.step_ns // 2) is None


def test_motor_sims_diag_as_its_node_sends_it_decodes():
    # every counter of the step, the node's own and the CPU meter's: a diag too big to decode is
    # dropped by every reader (status, bench, recorder) and the stack looks dead
    from shared.config import load_stack_config
    from shared.messages import Diag
    from shared.transport import CpuMeter
    from services.motor_sim.step import MotorSimStep
    values = {**MotorSimStep(load_stack_config()).figures(), "overruns": 0, "done": False, "started": True,
              "realtime_factor": 1.0, "bad_dropped": 0, **CpuMeter().figures()}
    d = Diag(seq=0, t_ns=0, service="motor_sim", values=values)
    assert Diag.decode(d.encode()).values == values
