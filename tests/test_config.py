"""Strict YAML configuration: the real stack.yaml loads; every malformed variant of it is refused
with a ConfigError naming file, line and dotted key. Variants are made by editing the real text,
so these tests follow the real schema."""
from __future__ import annotations

import dataclasses
import os
import re
import typing

import pytest
import yaml

from shared.config import (
    DEFAULT_CONFIG, CommandLimits, MotorSimConfig, PlannerConfig, StackConfig, StanceConfig,
    load_stack_config, load_yaml)
from shared.errors import ConfigError

REAL = DEFAULT_CONFIG.read_text()


# --------------------------------------------------------------------------- editing the real text
def key_index(text, dotted):
    """0-based index of the line holding the block-style key ``a.b.c`` (2-space indentation)."""
    lines = text.splitlines()
    start, indent, found = 0, 0, None
    for part in dotted.split("."):
        found = None
        for i in range(start, len(lines)):
            m = re.match(r"^( *)([A-Za-z_]\w*):", lines[i])
            if not m:
                continue
            if len(m.group(1)) < indent:
                break
            if len(m.group(1)) == indent and m.group(2) == part:
                found = i
                break
        assert found is not None, f"{dotted} not in stack.yaml"
        start, indent = found + 1, indent + 2
    return found


def set_value(dotted, value, text=REAL):
    lines = text.splitlines()
    i = key_index(text, dotted)
    key = dotted.split(".")[-1]
    lines[i] = " " * (2 * dotted.count(".")) + f"{key}: {value}"
    return "\n".join(lines) + "\n", i + 1


def insert_after(dotted, new_line, text=REAL):
    lines = text.splitlines()
    i = key_index(text, dotted)
    lines.insert(i + 1, new_line)
    return "\n".join(lines) + "\n", i + 2


def delete_key(dotted, text=REAL):
    """Delete a key line and, for a section, its indented block."""
    lines = text.splitlines()
    i = key_index(text, dotted)
    indent = 2 * dotted.count(".")
    j = i + 1
    while j < len(lines) and (lines[j].startswith(" " * (indent + 1)) or not lines[j].strip()):
        j += 1
    del lines[i:j]
    return "\n".join(lines) + "\n"


def write(tmp_path, text, name="stack.yaml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def error_of(path, cls=StackConfig):
    with pytest.raises(ConfigError) as ei:
        load_yaml(cls, path)
    return str(ei.value)


def names(cls):
    return [f.name for f in dataclasses.fields(cls)]


def assert_lists_valid_keys(msg, cls):
    assert "valid keys: " + ", ".join(names(cls)) in msg, msg


# --------------------------------------------------------------------------- the real file
def _plain(x):
    """Dataclass tree -> YAML-like tree (tuples as lists)."""
    if dataclasses.is_dataclass(x):
        return {f.name: _plain(getattr(x, f.name)) for f in dataclasses.fields(x)}
    if isinstance(x, tuple):
        return [_plain(e) for e in x]
    return x


def _expected(hint, raw):
    """Parsed YAML tree -> the values the loader must produce: numbers of float fields as floats
    (PyYAML reads an exponent without sign, 1.0e3, as a string), lists of tuple fields as lists."""
    if dataclasses.is_dataclass(hint):
        hints = typing.get_type_hints(hint)
        assert set(raw) == set(hints)
        return {n: _expected(hints[n], raw[n]) for n in hints}
    if typing.get_origin(hint) is tuple:
        return [_expected(typing.get_args(hint)[0], e) for e in raw]
    if hint is float:
        return float(raw)
    return raw


def _check_types(obj, cls):
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        val, hint = getattr(obj, f.name), hints[f.name]
        if dataclasses.is_dataclass(hint):
            assert type(val) is hint
            _check_types(val, hint)
        elif typing.get_origin(hint) is typing.Literal:
            assert val in typing.get_args(hint)
        elif typing.get_origin(hint) is tuple:
            assert type(val) is tuple and all(type(e) is typing.get_args(hint)[0] for e in val)
        else:
            assert type(val) is hint, (f.name, val, hint)


def test_real_stack_yaml_loads():
    cfg = load_stack_config()
    assert type(cfg) is StackConfig
    _check_types(cfg, StackConfig)
    assert _plain(cfg) == _expected(StackConfig, yaml.safe_load(REAL))   # every value as written
    assert load_yaml(StackConfig, DEFAULT_CONFIG) == cfg
    assert load_stack_config(DEFAULT_CONFIG) == cfg


def test_int_accepted_for_float_field_becomes_float(tmp_path):
    text, _ = set_value("motor_sim.kp", "50")
    cfg = load_stack_config(write(tmp_path, text))
    assert type(cfg.motor_sim.kp) is float and cfg.motor_sim.kp == 50.0


@pytest.mark.parametrize("value, expected", [("1.0e3", 1000.0), ("-2.5E-3", -0.0025), ("1e3", 1000.0)])
def test_exponent_notation_accepted_for_float_field(tmp_path, value, expected):
    text, _ = set_value("planner.stance.elbow", value)          # a field without a range: any sign
    cfg = load_stack_config(write(tmp_path, text))
    assert type(cfg.planner.stance.elbow) is float and cfg.planner.stance.elbow == expected


# --------------------------------------------------------------------------- unknown and missing keys
@pytest.mark.parametrize("after, new_key, cls", [
    ("motor_sim.kp", "kp_x", MotorSimConfig),
    ("planner.stance.knee", "hip", StanceConfig),
    ("seed", "speed", StackConfig),
    ("commands.vx", "vz", CommandLimits),
])
def test_unknown_key_names_file_line_path_and_valid_keys(tmp_path, after, new_key, cls):
    indent = " " * (2 * after.count("."))
    text, line = insert_after(after, f"{indent}{new_key}: 1.0")
    p = write(tmp_path, text)
    dotted = ".".join(after.split(".")[:-1] + [new_key])
    msg = error_of(p)
    assert msg.startswith(f"{p}:{line}: {dotted}: unknown key"), msg
    assert_lists_valid_keys(msg, cls)


@pytest.mark.parametrize("key, section_cls", [
    ("motor_sim.kd", MotorSimConfig),
    ("planner.stance.elbow", StanceConfig),
    ("lockstep", StackConfig),
    ("mode", StackConfig),
    ("commands.default_height", CommandLimits),
])
def test_missing_key_names_key_and_valid_keys(tmp_path, key, section_cls):
    p = write(tmp_path, delete_key(key))
    msg = error_of(p)
    section = ".".join(key.split(".")[:-1]) or "<root>"
    assert re.match(rf"^{re.escape(str(p))}:\d+: {re.escape(section)}: missing keys "
                    rf"{re.escape(key.split('.')[-1])};", msg), msg
    assert_lists_valid_keys(msg, section_cls)


# --------------------------------------------------------------------------- types
@pytest.mark.parametrize("key, value, expected", [
    ("motor_sim.kp", '"fifty"', "expected a finite number"),      # string for float
    ("motor_sim.kp", "fifty", "expected a finite number"),
    ("lockstep.delay_s", '"0.01"', "expected a finite number"),   # quoted number is a string
    ("motor_sim.kp", "true", "expected a finite number"),         # bool for float
    ("seed", "0.5", "expected an integer"),                       # float for int
    ("transport.base_port", "7447.0", "expected an integer"),
    ("recorder.queue_size", "true", "expected an integer"),       # bool for int
    ("recorder.full.state_every", "no", "expected an integer"),        # YAML 1.1 bool
    ("seed", '"0"', "expected an integer"),
    ("motor_sim.kp", ".nan", "expected a finite number"),         # NaN
    ("motor_sim.kd", ".inf", "expected a finite number"),
    ("planner.mu", "-.inf", "expected a finite number"),
    ("transport.host", "123", "expected a string"),
    ("transport.namespace", "true", "expected a string"),
    ("transport.robot", "null", "expected a string"),
    ("motor_sim.kp", "[50.0]", "expected a scalar"),
    ("planner.rate_hz", "{hz: 100.0}", "expected a scalar"),
])
def test_wrong_type_rejected_naming_key_and_line(tmp_path, key, value, expected):
    text, line = set_value(key, value)
    p = write(tmp_path, text)
    msg = error_of(p)
    assert msg.startswith(f"{p}:{line}: {key}: {expected}"), msg


def test_section_given_as_scalar_rejected(tmp_path):
    text = delete_key("planner.stance")
    text, line = insert_after("planner.min_normal_force", "  stance: 0.7", text)
    p = write(tmp_path, text)
    assert error_of(p).startswith(f"{p}:{line}: planner.stance: expected a mapping")


@pytest.mark.parametrize("key, value, choices", [
    ("mode", "simulated", ["realtime", "lockstep"]),
    ("mode", "Realtime", ["realtime", "lockstep"]),
    ("planner.mode", "walk", ["static", "nmpc"]),
    ("planner.mode", "1", ["static", "nmpc"]),
])
def test_literal_rejects_other_values_listing_choices(tmp_path, key, value, choices):
    text, line = set_value(key, value)
    p = write(tmp_path, text)
    msg = error_of(p)
    assert msg.startswith(f"{p}:{line}: {key}: {yaml.safe_load(value)!r} is not one of {choices}"), msg


@pytest.mark.parametrize("key, value", [("mode", "lockstep"), ("planner.mode", "nmpc")])
def test_literal_accepts_every_choice(tmp_path, key, value):
    text, _ = set_value(key, value)
    cfg = load_stack_config(write(tmp_path, text))
    obj = cfg
    for part in key.split("."):
        obj = getattr(obj, part)
    assert obj == value


# --------------------------------------------------------------------------- tuple fields
def test_tuple_field_flow_and_block_lists(tmp_path):
    real = load_stack_config().motor_sim.push_bodies
    assert type(real) is tuple and real == tuple(yaml.safe_load(REAL)["motor_sim"]["push_bodies"])
    block = "\n".join(f"    - {b}" for b in real)
    text, _ = set_value("motor_sim.push_bodies", "\n" + block)
    assert load_stack_config(write(tmp_path, text)).motor_sim.push_bodies == real
    text, _ = set_value("motor_sim.push_bodies", "[]")
    assert load_stack_config(write(tmp_path, text, "empty.yaml")).motor_sim.push_bodies == ()


@pytest.mark.parametrize("value, where, expected", [
    ("base", "motor_sim.push_bodies", "expected a list"),
    ("{base: 1}", "motor_sim.push_bodies", "expected a list"),
    ("[base, 3]", "motor_sim.push_bodies[1]", "expected a string, got 3"),
    ("[base, [left_foot]]", "motor_sim.push_bodies[1]", "expected a scalar"),
    ("[true]", "motor_sim.push_bodies[0]", "expected a string, got True"),
])
def test_tuple_field_rejects_bad_values(tmp_path, value, where, expected):
    text, line = set_value("motor_sim.push_bodies", value)
    p = write(tmp_path, text)
    msg = error_of(p)
    assert msg.startswith(f"{p}:{line}: {where}: {expected}"), msg


# --------------------------------------------------------------------------- duplicates, syntax, files
@pytest.mark.parametrize("key, line_text", [
    ("motor_sim.kd", "  kd: 3.0"), ("seed", "seed: 1"), ("planner.stance.knee", "    knee: 0.5")])
def test_duplicate_key_rejected(tmp_path, key, line_text):
    text, line = insert_after(key, line_text)
    p = write(tmp_path, text)
    msg = error_of(p)
    assert msg.startswith(f"{p}:{line}: {key}: duplicate key"), msg


def test_invalid_yaml_gives_file_and_line(tmp_path):
    text, line = set_value("motor_sim.kd", "2.0: 3")
    p = write(tmp_path, text)
    msg = error_of(p)
    assert msg.startswith(f"{p}:{line}: not valid YAML"), msg
    # an unclosed flow list is detected on the next line at the latest
    text, line = set_value("motor_sim.kd", "[2.0")
    p = write(tmp_path, text, "unclosed.yaml")
    m = re.match(rf"^{re.escape(str(p))}:(\d+): not valid YAML", error_of(p))
    assert m and line <= int(m.group(1)) <= line + 1
    p = write(tmp_path, REAL + "---\nseed: 1\n", "two_docs.yaml")
    assert re.match(rf"^{re.escape(str(p))}:\d+: not valid YAML", error_of(p))


def test_root_not_a_mapping_rejected(tmp_path):
    p = write(tmp_path, "- mode\n- seed\n")
    assert error_of(p).startswith(f"{p}:1: <root>: expected a mapping")


@pytest.mark.parametrize("text", ["", "\n\n", "# only a comment\n", REAL.split("mode:")[0]])
def test_empty_file_rejected(tmp_path, text):
    p = write(tmp_path, text)
    assert error_of(p) == f"{p}: empty file"


def test_unreadable_file_rejected(tmp_path):
    missing = tmp_path / "nope.yaml"
    assert error_of(missing).startswith(f"{missing}: cannot read")
    assert error_of(tmp_path).startswith(f"{tmp_path}: cannot read")     # a directory


@pytest.mark.skipif(os.geteuid() == 0, reason="root reads files whatever their mode")
def test_file_without_read_permission_rejected(tmp_path):
    p = write(tmp_path, REAL)
    p.chmod(0)
    try:
        assert error_of(p).startswith(f"{p}: cannot read")
    finally:
        p.chmod(0o600)


def test_non_utf8_file_rejected(tmp_path):
    p = tmp_path / "latin1.yaml"
    p.write_bytes(REAL.replace("namespace: wbmpc", "namespace: wbmpc\xe9").encode("latin-1"))
    assert error_of(p).startswith(f"{p}")


@pytest.mark.parametrize("value", ["!!int abc", "!!python/name:os.system", "!!float x"])
def test_bad_explicit_tag_rejected_naming_key(tmp_path, value):
    text, line = set_value("seed", value)
    p = write(tmp_path, text)
    assert error_of(p).startswith(f"{p}:{line}: seed")


# --------------------------------------------------------------------------- frozen, overrides
def test_configs_are_frozen():
    cfg = load_stack_config()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.seed = 1
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.motor_sim.kp = 1.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.planner.stance.knee = 0.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.commands.vx = 0.0
    assert isinstance(cfg.motor_sim.push_bodies, tuple)
    assert load_stack_config() == cfg


def test_load_stack_config_overrides(tmp_path):
    base = load_stack_config()
    assert base.mode == "realtime"
    cfg = load_stack_config(mode="lockstep", seed=42)
    assert cfg.mode == "lockstep" and cfg.seed == 42
    assert dataclasses.replace(cfg, mode=base.mode, seed=base.seed) == base   # nothing else changed
    assert base.mode == "realtime" and base.seed == yaml.safe_load(REAL)["seed"]
    text, _ = set_value("seed", "7")
    p = write(tmp_path, text)
    assert load_stack_config(p).seed == 7
    assert load_stack_config(p, seed=8).seed == 8
    assert load_stack_config(str(p), mode="lockstep").mode == "lockstep"


def test_sub_config_loads_alone(tmp_path):
    """load_yaml works for any config dataclass: the planner section of the real file alone."""
    section = yaml.safe_load(REAL)["planner"]
    p = write(tmp_path, yaml.safe_dump(section))
    assert _plain(load_yaml(PlannerConfig, p)) == _expected(PlannerConfig, section)
    assert load_yaml(PlannerConfig, p) == load_stack_config().planner


# --------------------------------------------------------------------------- ranges
@pytest.mark.parametrize("key,value,valid", [
    ("planner.rate_hz", "0.0", "valid range (0, inf)"),
    ("planner.nmpc.gait.duty", "1.5", "valid range (0.5, 1)"),
    ("planner.nmpc.gait.duty", "0.5", "valid range (0.5, 1)"),            # open end
    ("planner.nmpc.admm_iters", "0", "valid range [1, inf)"),
    ("motor_sim.kp", "-1.0", "valid range [0, inf)"),
    ("planner.nmpc.osqp_alpha", "2.0", "valid range (0, 2)"),
    ("planner.nmpc.gait.swing_height", "0.5", "valid range [0, 0.3]"),
    ("planner.nmpc.weights.posture", "-0.5", "valid range [0, inf)"),
    ("recorder.queue_size", "0", "valid range [1, inf)"),
    ("lockstep.delay_s", "-0.01", "valid range [0, inf)"),
    ("transport.base_port", "70000", "valid range [1, 65535]"),
    ("commands.height_min", "0.0", "valid range (0, 1]"),
    # relations between the fields of a section
    ("planner.dt_s", "0.9", "valid range (0, 0.8] (up to planner.horizon_s = 0.8)"),
    ("motor_sim.physics_dt", "0.002", "valid range (0, 0.001] (up to motor_sim.io_dt = 0.001)"),
    ("commands.default_height", "0.8", "valid range [0.45, 0.7] (commands.height_min to commands.height_max)"),
    ("planner.nmpc.line_search.alphas", "[0.5, 1.0]", "valid: at least one step size, strictly decreasing"),
])
def test_out_of_range_value_names_file_line_key_and_range(tmp_path, key, value, valid):
    text, line = set_value(key, value)
    p = write(tmp_path, text)
    assert error_of(p) == f"{p}:{line}: {key}: {yaml.safe_load(value)!r} is out of range; {valid}"


def test_gait_relation_names_the_line_of_the_field(tmp_path):
    text, _ = set_value("planner.nmpc.gait.toe_lag", "0.3")
    text, line = set_value("planner.nmpc.gait.heel_lead", "0.3", text)
    p = write(tmp_path, text)
    assert error_of(p) == (f"{p}:{line}: planner.nmpc.gait.heel_lead: 0.3 is out of range; valid range [0, 0.3) "
                           f"(heel_lead + toe_lag below duty = 0.6)")


def test_each_list_element_is_range_checked(tmp_path):
    text, line = set_value("planner.nmpc.line_search.alphas", "[1.0, 0.0]")
    p = write(tmp_path, text)
    assert error_of(p) == (f"{p}:{line}: planner.nmpc.line_search.alphas[1]: 0.0 is out of range; "
                           f"valid range (0, 1]")


def test_every_range_end_is_valid(tmp_path):
    """Closed ends and values just inside open ends load."""
    sets = ("planner.nmpc.gait.swing_height=0.3", "motor_sim.kp=0", "planner.dt_s=0.8",
            "planner.nmpc.gait.duty=0.9999", "commands.default_height=0.45", "planner.nmpc.admm_iters=1")
    cfg = load_stack_config(sets=sets)
    assert cfg.planner.nmpc.gait.swing_height == 0.3 and cfg.planner.dt_s == 0.8 and cfg.motor_sim.kp == 0.0


def test_override_out_of_range_names_key_and_range():
    with pytest.raises(ConfigError) as e:
        load_stack_config(sets=("planner.nmpc.gait.duty=1.5",))
    assert str(e.value) == ("override planner.nmpc.gait.duty: planner.nmpc.gait.duty: 1.5 is out of range; "
                            "valid range (0.5, 1)")
    with pytest.raises(ConfigError) as e:
        load_stack_config(sets=("planner.horizon_s=0.4", "planner.dt_s=0.5"))
    assert str(e.value) == ("override planner.horizon_s, planner.dt_s: planner.dt_s: 0.5 is out of range; "
                            "valid range (0, 0.4] (up to planner.horizon_s = 0.4)")


def test_relations_are_checked_after_all_overrides():
    """Moving both ends of a range in two overrides works in either order."""
    a = ("commands.height_min=0.75", "commands.height_max=0.9", "commands.default_height=0.8")
    assert load_stack_config(sets=a) == load_stack_config(sets=a[::-1])


def test_bad_gait_value_is_a_one_line_error_of_the_planner_service():
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "services.planner", "--set", "planner.nmpc.gait.duty=1.5"],
                       capture_output=True, text=True, timeout=120, cwd=DEFAULT_CONFIG.parent.parent.parent)
    assert r.returncode == 2
    assert r.stderr.strip() == ("planner: override planner.nmpc.gait.duty: planner.nmpc.gait.duty: 1.5 is out "
                                "of range; valid range (0.5, 1)")
    assert "Traceback" not in r.stderr and r.stdout == ""
