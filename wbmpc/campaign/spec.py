"""The campaign file: what to run, strictly parsed, and its expansion into runs.

A campaign is ``runs`` closed-loop runs per *cell* (one combination of factor levels), every run
``duration_s`` of simulated time from the standing pose with a constant velocity command drawn
uniformly from ``commands``. Keys (every one required unless marked optional)::

    name: quick
    seed: 0                  # run r of every cell has seed ``seed + r``
    runs: 20                 # runs per cell (the paper: 500)
    duration_s: 6.0          # simulated seconds per run
    commands:                # uniform ranges [lo, hi] of the constant command
      vx: [-1.0, 1.0]        # [m/s] (the paper: [-3, 3])
      vy: [0.0, 0.5]         # [m/s] (the paper: [0, 2])
      wz: [0.0, 1.0]         # [rad/s] (the paper: [0, 5])
    height: 0.65             # optional: commanded torso height [m] (default commands.default_height)
    horizon_s: 0.8           # optional: the NMPC horizon every dt is taken at (default 0.8)
    config: null             # optional: stack YAML (default deploy/config/stack.yaml)
    sets: []                 # optional: config overrides for every run (KEY=VALUE, as --set)
    collision_tolerance_m: 0.0   # optional: a self-collision is a violation of the simple model by more
    defaults:                # optional: the level of each factor a grid does not vary
      admm_iters: 20
    grids:                   # the cells: the union of the grids (a grid: every combination of its levels)
      - {admm_iters: [20, 50, 100, 200], inertia_pct: [0, 10, 20, 40]}
      - {admm_iters: [20, 200], dt_s: [0.025, 0.05]}

Factors (``FACTORS``; a factor not in ``defaults`` defaults to the stack config's value):

- ``admm_iters``: ADMM iterations per QP (``planner.nmpc.admm_iters``);
- ``inertia_pct``: +-% inertia randomisation of the plant's model (mass, CoM, inertia of each
  link; ``services/motor_sim/model_error.py``), the planner keeps the nominal model; default 0;
- ``dt_s``: the NMPC's knot spacing (``planner.dt_s``) at ``horizon_s`` (a whole number of knots);
- ``delay_s``: the computation delay in lockstep (``lockstep.delay_s``): 0 (zero) or a fixed delay
  [s]; ``measured`` (the planner's measured tick times) is not supported yet;
- ``cbf``: the control barrier function (paper eq. 11) on the planner's self-collision rows at the
  first knot (``planner.nmpc.cbf``): ``false`` or ``true``;
- ``collision_model``: the self-collision model of the planner (``planner.nmpc.collision``):
  ``simple`` (the plane at the left foot) or ``full`` (the 19 sphere pairs). The run's success
  criterion is the paper's in either case: no fall and the simple model's distance kept (``run.py``).
- ``collision_method``: how the planner handles those rows (``planner.nmpc.collision_method``):
  ``constraint`` (QP constraints at knots 1..N) or ``barrier`` (the relaxed-barrier penalty in the
  cost, ``services/planner/nmpc/barrier.py``); the same success criterion.

A value a factor does not support (yet) is rejected with the file, the line and what is
supported. To add a level, add it to the factor's ``supported`` map with the config overrides it
stands for.

Every run is a pure function of its cell and seed: the command is drawn from the seed, the plant's
inertia error from the seed too (``run.py``), with the same draws in every cell (paired
comparisons). Runs are ordered cell by cell, in the order the grids give them.
"""
from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import yaml

from shared.config import compose, load_stack_config, mapping_keys
from shared.errors import ConfigError


# ----------------------------------------------------------------------------- factors
@dataclass(frozen=True)
class Factor:
    """One factor of the grid: how a level is read and what it sets in the run's configuration."""

    name: str
    doc: str
    parse: Callable[[Any, str], Any]               #: (YAML value, "file:line: key") -> level
    sets: Callable[[Any, "Spec"], tuple[str, ...]]  #: level -> config overrides of the run
    default: Callable[[Any], Any]                  #: StackConfig -> the level when none is given
    short: str                                     #: prefix of the level in run ids


def _number(v: Any, where: str, *, integer: bool = False) -> float | int:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ConfigError(f"{where}: expected a {'whole number' if integer else 'finite number'}, got {v!r}")
    if integer:
        if int(v) != v:
            raise ConfigError(f"{where}: expected a whole number, got {v!r}")
        return int(v)
    return float(v)


def _admm(v, where):
    n = _number(v, where, integer=True)
    if n < 1:
        raise ConfigError(f"{where}: {n}: ADMM iterations must be at least 1")
    return n


def _inertia(v, where):
    x = _number(v, where)
    if not 0.0 <= x < 100.0:
        raise ConfigError(f"{where}: {x}: the inertia randomisation is a percentage in [0, 100)")
    return x


def _dt(v, where):
    x = _number(v, where)
    if not x > 0:
        raise ConfigError(f"{where}: {x}: dt must be positive [s]")
    return x


def _delay(v, where):
    if isinstance(v, str):
        if v == "zero":
            return 0.0
        if v == "measured":
            raise ConfigError(f"{where}: measured: not supported yet (a delay equal to the planner's "
                              f"measured tick times); give 0 (zero delay) or a fixed delay in seconds")
        raise ConfigError(f"{where}: {v!r}: give 0 or zero (no delay), a fixed delay in seconds, or "
                          f"measured (not supported yet)")
    x = _number(v, where)
    if x < 0:
        raise ConfigError(f"{where}: {x}: a delay cannot be negative")
    return x


def _choice(supported: dict, what: str) -> Callable[[Any, str], Any]:
    def parse(v, where):
        if v in supported and type(v) is type(next(iter(supported))):
            return v
        raise ConfigError(f"{where}: {json.dumps(v)} is not a level of this factor ({what}); supported: "
                          f"{', '.join(json.dumps(k) for k in supported)}")
    return parse


def _nmpc_choice(name: str, doc: str, key: str, values: tuple, short: str) -> Factor:
    """A factor whose levels are the values ``values`` of ``planner.nmpc.<key>``; each level sets
    ``planner.nmpc.<key>=<level>`` (booleans as true / false)."""
    def text(v):
        return str(v).lower() if isinstance(v, bool) else str(v)
    levels = {v: (f"planner.nmpc.{key}={text(v)}",) for v in values}
    return Factor(name, doc, _choice(levels, " or ".join(text(v) for v in values)),
                  lambda v, s: levels[v], lambda c: getattr(c.planner.nmpc, key), short)


def _dt_sets(dt: float, spec: "Spec") -> tuple[str, ...]:
    n = spec.horizon_s / dt
    if abs(n - round(n)) > 1e-9:
        raise ConfigError(f"{spec.path}: dt_s {dt}: the horizon {spec.horizon_s} s is not a whole "
                          f"number of knots at this dt ({n:.3f})")
    return (f"planner.horizon_s={spec.horizon_s!r}", f"planner.dt_s={dt!r}")


FACTORS: dict[str, Factor] = {f.name: f for f in (
    Factor("admm_iters", "ADMM iterations per QP", _admm,
           lambda v, s: (f"planner.nmpc.admm_iters={v}",), lambda c: c.planner.nmpc.admm_iters, "admm"),
    Factor("inertia_pct", "+-% inertia randomisation of the plant (mass, CoM, inertia of each link)",
           _inertia, lambda v, s: (), lambda c: 0.0, "inertia"),
    Factor("dt_s", "knot spacing of the NMPC [s] at horizon_s", _dt, _dt_sets,
           lambda c: c.planner.dt_s, "dt"),
    Factor("delay_s", "computation delay in lockstep [s] (0: none)", _delay,
           lambda v, s: (f"lockstep.delay_s={v!r}",), lambda c: c.lockstep.delay_s, "delay"),
    _nmpc_choice("cbf", "control barrier function on the self-collision constraint", "cbf",
                 (False, True), "cbf"),
    _nmpc_choice("collision_model", "the planner's self-collision model", "collision",
                 ("simple", "full"), "coll"),
    _nmpc_choice("collision_method", "how the planner handles its self-collision rows",
                 "collision_method", ("constraint", "barrier"), "cmeth"),
)}


# ----------------------------------------------------------------------------- the spec
@dataclass(frozen=True)
class Spec:
    path: str
    name: str
    seed: int
    runs: int
    duration_s: float
    commands: dict            #: "vx" | "vy" | "wz" -> (lo, hi)
    height: float | None
    horizon_s: float
    config: str | None
    sets: tuple[str, ...]
    collision_tolerance_m: float
    defaults: dict            #: factor -> level
    grids: tuple              #: of dicts factor -> tuple of levels

    def as_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d.pop("path")
        return d


_REQUIRED = ("name", "seed", "runs", "duration_s", "commands", "grids")
_OPTIONAL = ("height", "horizon_s", "config", "sets", "collision_tolerance_m", "defaults")


def _value(node: yaml.Node, where: str) -> Any:
    try:
        return yaml.safe_load(yaml.serialize(node))
    except yaml.YAMLError as e:
        raise ConfigError(f"{where}: invalid value ({e})") from None


def load_spec(path: str | Path) -> Spec:
    """Read and check a campaign file (ConfigError naming the file, line and key)."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as e:
        raise ConfigError(f"{p}: cannot read: {e.strerror}") from None
    src = str(p)
    root = compose(text, src)
    keys = mapping_keys(root, src, "", _REQUIRED, _OPTIONAL)

    def where(node: yaml.Node, key: str) -> str:
        return f"{src}:{node.start_mark.line + 1}: {key}"

    def get(key: str, default: Any = None) -> tuple[Any, str]:
        if key not in keys:
            return default, f"{src}: {key}"
        node = keys[key][1]
        return _value(node, where(node, key)), where(node, key)

    name, w = get("name")
    if not isinstance(name, str) or not name.strip():
        raise ConfigError(f"{w}: expected a name")
    seed, w = get("seed")
    seed = _number(seed, w, integer=True)
    if seed < 0:
        raise ConfigError(f"{w}: the seed must be >= 0")
    runs, w = get("runs")
    runs = _number(runs, w, integer=True)
    if runs < 1:
        raise ConfigError(f"{w}: at least one run per cell")
    duration, w = get("duration_s")
    duration = _number(duration, w)
    if not duration > 0:
        raise ConfigError(f"{w}: must be positive")
    cnode = keys["commands"][1]
    cmds = {}
    for k, (_, vnode) in mapping_keys(cnode, src, "commands", ("vx", "vy", "wz")).items():
        v, w = _value(vnode, where(vnode, f"commands.{k}")), where(vnode, f"commands.{k}")
        if not (isinstance(v, list) and len(v) == 2):
            raise ConfigError(f"{w}: expected a range [lo, hi]")
        lo, hi = (_number(x, w) for x in v)
        if lo > hi:
            raise ConfigError(f"{w}: [{lo}, {hi}]: lo above hi")
        cmds[k] = (lo, hi)
    height, w = get("height")
    if height is not None:
        height = _number(height, w)
        if not height > 0:
            raise ConfigError(f"{w}: must be positive [m]")
    horizon, w = get("horizon_s", 0.8)
    horizon = _number(horizon, w)
    if not horizon > 0:
        raise ConfigError(f"{w}: must be positive [s]")
    config, w = get("config")
    if config is not None and not isinstance(config, str):
        raise ConfigError(f"{w}: expected a path or null")
    if config is not None and not Path(config).is_absolute():
        config = str((p.parent / config).resolve()) if (p.parent / config).exists() else config
    sets, w = get("sets", [])
    if not isinstance(sets, list) or not all(isinstance(s, str) and "=" in s for s in sets):
        raise ConfigError(f"{w}: expected a list of KEY=VALUE strings")
    tol, w = get("collision_tolerance_m", 0.0)
    tol = _number(tol, w)
    if tol < 0:
        raise ConfigError(f"{w}: cannot be negative [m]")

    def levels_of(node: yaml.Node, path: str, many: bool) -> dict:
        out = {}
        for k, (knode, vnode) in mapping_keys(node, src, path, (), tuple(FACTORS)).items():
            w = where(vnode, f"{path}.{k}")
            v = _value(vnode, w)
            if many:
                if not isinstance(v, list) or not v:
                    raise ConfigError(f"{w}: expected a non-empty list of levels")
                lv = tuple(FACTORS[k].parse(x, w) for x in v)
                if len(set(lv)) != len(lv):
                    raise ConfigError(f"{w}: a level is given twice")
                out[k] = lv
            else:
                out[k] = FACTORS[k].parse(v, w)
        return out

    defaults = levels_of(keys["defaults"][1], "defaults", False) if "defaults" in keys else {}
    gnode = keys["grids"][1]
    if not isinstance(gnode, yaml.SequenceNode) or not gnode.value:
        raise ConfigError(f"{where(gnode, 'grids')}: expected a non-empty list of grids (factor: [levels])")
    grids = tuple(levels_of(g, f"grids[{i}]", True) for i, g in enumerate(gnode.value))
    spec = Spec(src, name.strip(), seed, runs, duration, cmds, height, horizon, config, tuple(sets), tol,
                defaults, grids)
    return spec


# ----------------------------------------------------------------------------- expansion
@dataclass(frozen=True)
class Job:
    """One run: everything a worker needs (picklable)."""

    index: int                 #: position in the campaign (cell-major)
    run_id: str
    cell: int                  #: index of the cell
    replicate: int
    seed: int
    factors: dict              #: factor -> level
    command: tuple             #: (vx, vy, wz, height)
    duration_s: float
    collision_tolerance_m: float
    config: Any                #: the run's StackConfig (lockstep)


def _level_text(v: Any) -> str:
    if isinstance(v, bool):
        return "1" if v else "0"
    return f"{v:g}" if isinstance(v, float) else str(v)


def cell_id(factors: dict) -> str:
    return "_".join(f"{FACTORS[k].short}{_level_text(v)}" for k, v in factors.items())


def cells(spec: Spec, base_cfg) -> list[dict]:
    """The cells (factor -> level, in ``FACTORS`` order): the union of the grids, first
    appearance first."""
    default = {k: spec.defaults.get(k, f.default(base_cfg)) for k, f in FACTORS.items()}
    out, seen = [], set()
    for g in spec.grids:
        names = list(FACTORS)
        for combo in itertools.product(*[g.get(k, (default[k],)) for k in names]):
            c = dict(zip(names, combo))
            key = tuple(c.items())
            if key not in seen:
                seen.add(key)
                out.append(c)
    return out


def draw_command(spec: Spec, seed: int) -> tuple[float, float, float]:
    """The constant command of the runs with ``seed``: (vx, vy, wz) uniform in the spec's ranges."""
    rng = np.random.default_rng(seed)
    return tuple(float(rng.uniform(*spec.commands[k])) for k in ("vx", "vy", "wz"))


def expand(spec: Spec) -> tuple[list[Job], dict]:
    """The campaign's runs, in order, and its identity (a dict whose hash ``identity_hash``
    guards ``--resume``: the spec, the cells and the effective config of every cell)."""
    base = load_stack_config(spec.config, sets=spec.sets, mode="lockstep")
    height = spec.height if spec.height is not None else base.commands.default_height
    jobs, configs = [], []
    for ci, c in enumerate(cells(spec, base)):
        sets = tuple(s for k, v in c.items() for s in FACTORS[k].sets(v, spec))
        try:
            cfg = load_stack_config(spec.config, sets=(*spec.sets, *sets), mode="lockstep")
        except ConfigError as e:
            raise ConfigError(f"{spec.path}: cell {cell_id(c)}: {e}") from None
        configs.append(dataclasses.asdict(cfg))
        cid = cell_id(c)
        for r in range(spec.runs):
            seed = spec.seed + r
            jobs.append(Job(len(jobs), f"{cid}-r{r:04d}", ci, r, seed, dict(c), (*draw_command(spec, seed), height),
                            spec.duration_s, spec.collision_tolerance_m, cfg))
    ident = {"spec": spec.as_dict(), "cells": [cell_id(c) for c in cells(spec, base)], "configs": configs}
    return jobs, ident


def identity_hash(ident: dict) -> str:
    return hashlib.sha256(json.dumps(ident, sort_keys=True, default=str).encode()).hexdigest()[:16]
