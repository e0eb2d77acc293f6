"""`wbmpc bench stack`: the supervised stack in real time, walked through a scripted profile.

It first times the planner alone (in process, the code behind `wbmpc bench planner`, a few
seconds: ``planner_isolated_tick_ms``, and the machine's speed right after it:
``host_mj_step_us``, wbmpc/hostref.py), then starts every service under supervisord in realtime
(recorder on), drives a forward / turn / stop profile through the commander API and records, as a
tool session: every service's diag (their own CPU meter: ``cpu_s`` and ``cpu_wall_s``, see
shared/transport.py), the arrival time of every state, setpoint and plan, and the plans' timings.
After the stack is down it times the planner alone once more (``planner_isolated_after``,
``host_mj_step_us_after``): the machine's speed moves within minutes, and the two show by how much
it moved while the stack ran (``planner_isolated_tick_ms`` stays the figure taken before).

Figures are taken over the window from the start of the profile (after ``settle_s``) to its end:

- ``cpu_cores`` per service: its CPU seconds per wall second over the window, from its diag;
- ``gc_max_ms`` and ``gc_cores`` per service: its longest garbage-collector pause in the window
  and the seconds paused per wall second (its diag's ``gc_max_ms``, ``gc_s``);
- ``put_max_ms`` per service: its longest Zenoh put in the window, wall time (its diag's
  ``put_ms_max``: a put that waited for a consumer's queue space, or for the GIL, shows here);
- ``realtime_factor``: simulated over wall seconds of motor_sim, from its diag;
  ``motor_sim_physics_cores``: the part of motor_sim's time spent in ``mj_step`` (MuJoCo's own
  step timer, per wall second, which also counts the time motor_sim was preempted inside it);
  ``motor_sim_physics_cpu_cores``: the same steps by motor_sim's thread CPU clock (the physics'
  share of motor_sim's cores; the rest is I/O and bookkeeping);
- ``interpolator_hz``: plant ticks the interpolator sent a setpoint for, per simulated second (its
  diag ``ticks``: a realtime window covers several ticks, each counted once);
  ``interpolator_messages_hz``: its setpoint messages per simulated second;
- ``setpoints_used_fraction``: plant ticks stepped with a new setpoint / plant ticks (motor_sim);
- ``latency_ms``: simulated time from the state a setpoint was computed from to the tick it was
  applied at, median and p99 (motor_sim's histogram, in whole ticks of 1 ms);
- ``planner_hz`` (plans per simulated second, from the plans' t0), ``planner_tick_ms``;
  ``planner_coarse_fraction``: the share of the plans made by the coarse NMPC (``planner.coarse``:
  fewer knots than ``fine_knots``), and ``planner_tick_ms_fine`` / ``_coarse``: the tick median and
  p90 of each (the fine one is what ``planner_isolated_tick_ms`` times);
- ``loops``: rate and period p50 / p99 of each loop's output stream as it arrives here (states:
  motor_sim, one every ``interpolator.window_every_ticks`` ticks in realtime, i.e. 100 Hz from its
  1 kHz loop; setpoints: interpolator; plans: planner), and overruns where the loop counts them.
"""
from __future__ import annotations

import dataclasses
import sys
import threading
import time

import numpy as np

from shared.config import load_stack_config
from shared.errors import WbmpcError
from shared.messages import Diag, Plan
from shared.placement import Placement
from shared.transport import Node
from wbmpc.hostref import describe
from wbmpc.run import write_json
from wbmpc.stack import Stack, new_run_dir

SERVICES = ("planner", "interpolator", "motor_sim", "recorder")


def profile_points(duration_s: float) -> list[tuple[float, float, float, float]]:
    """(t_s, vx, vy, wz) waypoints: stand, ramp to 0.5 m/s forward, hold, turn in place at
    1 rad/s, stop; scaled to ``duration_s``."""
    d = float(duration_s)
    return [(0.0, 0.0, 0.0, 0.0), (0.1 * d, 0.5, 0.0, 0.0), (0.45 * d, 0.5, 0.0, 0.0),
            (0.5 * d, 0.0, 0.0, 1.0), (0.8 * d, 0.0, 0.0, 1.0), (0.85 * d, 0.0, 0.0, 0.0),
            (d, 0.0, 0.0, 0.0)]


def _pct(x, q) -> float | None:
    return float(np.percentile(np.asarray(x, float), q)) if len(x) else None


def _hist_quantile(hist: list[int], q: float) -> float | None:
    """Smallest bin k with at least ``q`` of the counts at or below it (None if empty)."""
    total = sum(hist)
    if total <= 0:
        return None
    acc = 0
    for k, n in enumerate(hist):
        acc += n
        if acc >= q * total:
            return float(k)
    return float(len(hist) - 1)


def _window(diags: list[tuple[float, dict]], t0: float, t1: float) -> tuple[dict, dict] | None:
    """First and last diag values received within [t0, t1] (wall clock of the bench)."""
    inside = [v for t, v in diags if t0 <= t <= t1]
    return (inside[0], inside[-1]) if len(inside) >= 2 else None


def _delta(a: dict, b: dict, key: str) -> float:
    return float(b.get(key, 0)) - float(a.get(key, 0))


def cpu_cores_from_diags(first: dict, last: dict) -> float | None:
    """A service's CPU cores over the window between two of its diags (their ``cpu_s`` and
    ``cpu_wall_s``, the service's own CPU meter); None if the diags carry no CPU figures."""
    if "cpu_s" not in first or "cpu_s" not in last:
        return None
    wall = _delta(first, last, "cpu_wall_s")
    return _delta(first, last, "cpu_s") / wall if wall > 0 else None


def stack_figures(diags: dict[str, list[tuple[float, dict]]], plans: list[tuple[float, Plan]],
                  arrivals: dict[str, list[float]], t0: float, t1: float, io_dt_s: float,
                  fine_knots: int | None = None) -> dict:
    """The benchmark's figures over the wall-clock window [t0, t1] from what was recorded.

    ``diags``: service -> [(arrival time, diag values)]; ``plans``: [(arrival time, plan)];
    ``arrivals``: stream ('state', 'setpoint', 'plan') -> arrival times [s]; ``fine_knots``: the
    planner's knot count at ``planner.dt_s`` (plans with fewer are the coarse NMPC's; None: the most
    in the window)."""
    out: dict = {"window_s": t1 - t0}
    win = {s: _window(diags.get(s, []), t0, t1) for s in SERVICES}
    cores = {s: (cpu_cores_from_diags(*win[s]) if win[s] else None) for s in SERVICES}
    known = [c for c in cores.values() if c is not None]
    out["cpu_cores"] = {**cores, "total": float(sum(known)) if len(known) == len(SERVICES) else None}
    # garbage-collector pauses per service: the longest in the window (each diag carries the longest
    # since the one before) and the seconds paused per wall second
    gc_max, gc_share = {}, {}
    for s in SERVICES:
        inside = [v for t, v in diags.get(s, []) if t0 <= t <= t1 and "gc_max_ms" in v]
        gc_max[s] = max((float(v["gc_max_ms"]) for v in inside[1:]), default=None)
        w = win[s]
        wall = _delta(*w, "cpu_wall_s") if w and "gc_s" in w[1] else 0.0
        gc_share[s] = _delta(*w, "gc_s") / wall if wall > 0 else None
    out["gc_max_ms"], out["gc_cores"] = gc_max, gc_share
    # the longest put of each service in the window (a put waiting for a consumer's queue space)
    out["put_max_ms"] = {s: max((float(v["put_ms_max"]) for t, v in diags.get(s, [])[1:]
                                 if t0 <= t <= t1 and "put_ms_max" in v), default=None) for s in SERVICES}

    ms = win["motor_sim"]
    if ms:
        a, b = ms
        wall = _delta(a, b, "cpu_wall_s")
        out["realtime_factor"] = _delta(a, b, "sim_time_s") / wall if wall > 0 else None
        ticks = _delta(a, b, "ticks")
        out["setpoints_used_fraction"] = _delta(a, b, "ticks_new_setpoint") / ticks if ticks > 0 else None
        hist = [int(_delta(a, b, f"latency_ticks_{k}")) for k in range(64) if f"latency_ticks_{k}" in b]
        med, p99 = _hist_quantile(hist, 0.5), _hist_quantile(hist, 0.99)
        io_ms = io_dt_s * 1e3
        out["latency_ms"] = {"median": None if med is None else med * io_ms,
                             "p99": None if p99 is None else p99 * io_ms,
                             "samples": int(sum(hist))}
        out["motor_sim_overruns"] = int(_delta(a, b, "overruns"))
        # mj_step's share of motor_sim (MuJoCo's step timer; an episode restarts it at 0)
        phys = _delta(a, b, "physics_s")
        out["motor_sim_physics_cores"] = phys / wall if wall > 0 and "physics_s" in b and phys >= 0 else None
        # the same by motor_sim's thread CPU clock: the physics' own share of motor_sim's cores
        cpu = _delta(a, b, "physics_cpu_s")
        out["motor_sim_physics_cpu_cores"] = (cpu / wall if wall > 0 and "physics_cpu_s" in b and cpu >= 0
                                              else None)
        out["motor_sim_ticks"] = int(ticks)
    else:
        out.update(realtime_factor=None, setpoints_used_fraction=None,
                   latency_ms={"median": None, "p99": None, "samples": 0})
    ip = win["interpolator"]
    if ip:
        a, b = ip
        sim = (float(b.get("sim_t_ns", 0)) - float(a.get("sim_t_ns", 0))) * 1e-9
        # plant ticks the interpolator sent a setpoint for (a window covers several), per sim second
        out["interpolator_hz"] = _delta(a, b, "ticks") / sim if sim > 0 else None
        out["interpolator_messages_hz"] = (_delta(a, b, "windows_sent") / sim if sim > 0 and "windows_sent" in b
                                           else out["interpolator_hz"])
        out["interpolator_fallback_ticks"] = int(_delta(a, b, "fallback_ticks"))
    else:
        out["interpolator_hz"] = None
    pl = win["planner"]
    out["planner_overruns"] = int(_delta(*pl, "overruns")) if pl else None
    inside = [p for t, p in plans if t0 <= t <= t1]
    t0s = np.array([p.t_ns for p in inside], dtype=np.int64)
    span = (t0s[-1] - t0s[0]) * 1e-9 if len(t0s) > 1 else 0.0
    out["planner_hz"] = float((len(t0s) - 1) / span) if span > 0 else None
    tot = [p.timing_ms.get("total", 0.0) for p in inside]
    out["planner_tick_ms"] = {"median": _pct(tot, 50), "p90": _pct(tot, 90)}
    knots = [len(p.knots_s) - 1 for p in inside]
    n_fine = fine_knots if fine_knots is not None else max(knots, default=0)
    fine = [x for x, n in zip(tot, knots) if n >= n_fine]
    coarse = [x for x, n in zip(tot, knots) if n < n_fine]
    out["planner_coarse_fraction"] = len(coarse) / len(inside) if inside else None
    out["planner_tick_ms_fine"] = {"median": _pct(fine, 50), "p90": _pct(fine, 90), "plans": len(fine)}
    out["planner_tick_ms_coarse"] = {"median": _pct(coarse, 50), "p90": _pct(coarse, 90), "plans": len(coarse)}
    out["planner_backends"] = sorted({p.backend for p in inside})

    loops = {}
    for stream, service in (("state", "motor_sim"), ("setpoint", "interpolator"), ("plan", "planner")):
        t = np.array([x for x in arrivals.get(stream, []) if t0 <= x <= t1])
        per = np.diff(t) * 1e3
        loops[service] = {"stream": stream, "rate_hz": float((len(t) - 1) / (t[-1] - t[0])) if len(t) > 1 else None,
                          "period_ms": {"p50": _pct(per, 50), "p99": _pct(per, 99)}}
    loops["motor_sim"]["overruns"] = out.get("motor_sim_overruns")
    loops["planner"]["overruns"] = out.get("planner_overruns")
    out["loops"] = loops
    return out


class _Recorder:
    """What the bench's tool session receives (arrival times on its own monotonic clock)."""

    def __init__(self, node: Node):
        self.diags: dict[str, list[tuple[float, dict]]] = {s: [] for s in SERVICES}
        self._raw_plans: list[tuple[float, bytes]] = []
        self.arrivals: dict[str, list[float]] = {"state": [], "setpoint": [], "plan": []}
        self.fell = False
        self.last_state_t_ns = 0
        self._lock = threading.Lock()
        t = node.topics
        # arrivals are stamped on Zenoh's receiving thread (direct); the plans are kept as they
        # came and decoded after the run (:meth:`decoded_plans`), the diags decoded on Zenoh's
        # Python callback thread
        node.subscribe_raw(t.state, self._on_state, direct=True)
        node.subscribe_raw(t.setpoint, lambda _k, _d: self.arrivals["setpoint"].append(time.monotonic()),
                           direct=True)
        node.subscribe_raw(t.plan, self._on_plan, direct=True)
        node.subscribe_raw(t.diag_all, self._on_diag)

    def _on_state(self, _key, _data):
        # only the arrival (not decoded: the bench's session is kept light, it shares the CPUs
        # with the stack it measures); the fall and the clock come from motor_sim's diag
        self.arrivals["state"].append(time.monotonic())

    def _on_plan(self, _key, data):
        now = time.monotonic()
        self.arrivals["plan"].append(now)
        self._raw_plans.append((now, data))

    def decoded_plans(self) -> list[tuple[float, Plan]]:
        """(arrival, plan) of every plan received that decodes (decodes them all: call once)."""
        out = []
        for now, data in self._raw_plans:
            try:
                out.append((now, Plan.decode(data)))
            except Exception:
                pass
        return out

    def _on_diag(self, _key, data):
        now = time.monotonic()
        try:
            d = Diag.decode(data)
        except Exception:
            return
        if d.service in self.diags:
            self.diags[d.service].append((now, {**d.values, "sim_t_ns": d.t_ns}))
        if d.service == "motor_sim":
            self.fell = self.fell or bool(d.values.get("fell")) or int(d.values.get("falls", 0)) > 0
            self.last_state_t_ns = max(self.last_state_t_ns, d.t_ns)

    def latest(self, service: str) -> dict:
        items = self.diags.get(service) or []
        return items[-1][1] if items else {}


def _say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def bench_stack(duration_s: float = 30.0, config: str | None = None, sets: tuple[str, ...] = (),
                base_port: int | None = None, settle_s: float = 1.0, isolated_ticks: int = 150,
                start_timeout_s: float = 120.0) -> dict:
    """Run the benchmark; returns the figures (see the module doc)."""
    if not duration_s > 2 * settle_s:
        raise WbmpcError(f"--duration {duration_s}: must be longer than twice the settle time ({settle_s} s)")
    cfg = load_stack_config(config, sets=tuple(sets))
    if base_port is not None:
        cfg = dataclasses.replace(cfg, transport=dataclasses.replace(cfg.transport, base_port=base_port))
    if cfg.transport.acl:
        raise WbmpcError("bench stack: transport.acl is on; run it with the default (acl: false)")
    out: dict = {"duration_s": duration_s, "qp_backend": cfg.planner.nmpc.qp_backend,
                 "planner_mode": cfg.planner.mode, "mode": "realtime", "transport": "zenoh", "recorder": True}

    from wbmpc.bench import bench_planner

    def isolated(when: str) -> dict:
        _say(f"bench stack: the planner alone {when} ({isolated_ticks} ticks in process) ...")
        return bench_planner(cfg.planner.dt_s, cfg.planner.nmpc.admm_iters, cfg.planner.nmpc.collision,
                             isolated_ticks, 20, 0.5, config, tuple(sets), cfg.planner.nmpc.cbf)

    iso = isolated("first")
    out["planner_isolated_tick_ms"] = iso["total_ms"]["median"]
    out["host_mj_step_us"] = iso["host_mj_step_us"]
    out["planner_isolated"] = {"median": iso["total_ms"]["median"], "p90": iso["total_ms"]["p90"],
                               "ticks": iso["ticks"]}

    run_dir = new_run_dir("bench-stack")
    stack = Stack(run_dir, config=config, mode="realtime", seed=cfg.seed,
                  base_port=cfg.transport.base_port, sets=tuple(sets))
    out["run_dir"] = str(run_dir)
    _say(f"starting the stack (realtime, recorder on) in {run_dir}")
    node = None
    stack.up()
    # from here the bench is an observer: off the planner's solver CPU like the stack's other threads
    # (after the stack started: a child inherits its parent's CPUs, and the stack must keep all of them)
    Placement("tool", "realtime", cfg.cpus.placement).apply()
    try:
        node = Node(cfg.transport, None)
        rec = _Recorder(node)
        missing = node.wait_alive(set(SERVICES), timeout=start_timeout_s)
        if missing:
            raise WbmpcError(f"services not reachable over Zenoh: {sorted(missing)}; see {run_dir / 'logs'}")
        deadline = time.monotonic() + start_timeout_s
        while not rec.latest("motor_sim").get("started") and time.monotonic() < deadline:
            time.sleep(0.1)          # motor_sim starts its clock once the first plan is in
        if not rec.latest("motor_sim").get("started"):
            raise WbmpcError(f"motor_sim did not start its clock within {start_timeout_s} s; see {run_dir / 'logs'}")
        from services.commander.api import Commander
        with Commander(config, base_port=cfg.transport.base_port, connect_timeout=20.0) as cmd:
            _say(f"walking the profile for {duration_s:.0f} s (forward 0.5 m/s, turn 1 rad/s, stop) ...")
            cpu0, wall0 = time.process_time(), time.monotonic()
            t_start = time.monotonic()
            cmd.profile(profile_points(duration_s), period=0.05)
            t_end = time.monotonic()
            out["bench_cpu_cores"] = (time.process_time() - cpu0) / (time.monotonic() - wall0)
        time.sleep(2.5 * max(cfg.motor_sim.diag_period_s, cfg.planner.diag_period_s, 0.5))
        out.update(stack_figures(rec.diags, rec.decoded_plans(), rec.arrivals, t_start + settle_s, t_end,
                                 cfg.motor_sim.io_dt, int(round(cfg.planner.horizon_s / cfg.planner.dt_s))))
        out["fell"] = bool(rec.fell or rec.latest("motor_sim").get("fell", False))
        out["sim_time_s"] = rec.last_state_t_ns * 1e-9
        out["recorder_dropped_queue"] = rec.latest("recorder").get("dropped_queue")
    finally:
        if node is not None:
            node.close()
        _say("stopping the stack ...")
        stack.down()
    # the planner alone once more: the host's speed moves within minutes, and the ratio of the realtime
    # tick to the isolated one means little if the two were taken at different speeds
    after = isolated("again")
    out["planner_isolated_after"] = {"median": after["total_ms"]["median"], "p90": after["total_ms"]["p90"],
                                     "ticks": after["ticks"]}
    out["host_mj_step_us_after"] = after["host_mj_step_us"]
    return out


def _f(x, fmt="{:.2f}") -> str:
    return "-" if x is None else fmt.format(x)


def print_stack_table(r: dict) -> None:
    c = r["cpu_cores"]
    print(f"stack bench: {r['duration_s']:.0f} s realtime over Zenoh, recorder on, QP backend {r['qp_backend']}; "
          f"window {r['window_s']:.1f} s; fell: {r['fell']}")
    print(f"{'service':>22} {'cores':>6} {'rate [Hz]':>10} {'period p50':>11} {'p99 [ms]':>9} {'overruns':>9}"
          f" {'gc max [ms]':>11} {'put max [ms]':>12}   (rate and period: of its output stream as it arrives here)")
    for s in SERVICES:
        lp = r["loops"].get(s, {})
        per = lp.get("period_ms", {})
        name = f"{s} ({lp['stream']}s)" if lp.get("stream") else s
        print(f"{name:>22} {_f(c.get(s))} {_f(lp.get('rate_hz'), '{:10.1f}'):>10} {_f(per.get('p50'), '{:.3f}'):>11} "
              f"{_f(per.get('p99'), '{:.3f}'):>9} {_f(lp.get('overruns'), '{:d}'):>9} "
              f"{_f(r.get('gc_max_ms', {}).get(s), '{:.1f}'):>11} {_f(r.get('put_max_ms', {}).get(s), '{:.1f}'):>12}")
    print(f"{'total':>22} {_f(c.get('total'))}   (the bench's own session: {_f(r.get('bench_cpu_cores'))} cores; "
          f"motor_sim's mj_step: {_f(r.get('motor_sim_physics_cores'))} of wall time, "
          f"{_f(r.get('motor_sim_physics_cpu_cores'))} of CPU)")
    print(f"real-time factor {_f(r['realtime_factor'], '{:.3f}')}; interpolator {_f(r['interpolator_hz'], '{:.1f}')} "
          f"ticks per simulated second (in {_f(r.get('interpolator_messages_hz'), '{:.1f}')} messages); setpoints used {_f(r['setpoints_used_fraction'] and 100 * r['setpoints_used_fraction'], '{:.1f}')} % "
          f"of plant ticks; state-to-setpoint latency median {_f(r['latency_ms']['median'], '{:.1f}')} ms, "
          f"p99 {_f(r['latency_ms']['p99'], '{:.1f}')} ms")
    t = r["planner_tick_ms"]
    print(f"planner {_f(r['planner_hz'], '{:.1f}')} plans per simulated second; tick median {_f(t['median'])} ms, "
          f"p90 {_f(t['p90'])} ms; isolated (in process, same build) median {_f(r['planner_isolated_tick_ms'])} ms")
    if r.get("planner_coarse_fraction"):
        tf, tc = r["planner_tick_ms_fine"], r["planner_tick_ms_coarse"]
        print(f"  of them coarse (planner.coarse, slow ticks): {100 * r['planner_coarse_fraction']:.1f} %, tick median "
              f"{_f(tc['median'])} ms; fine: tick median {_f(tf['median'])} ms, p90 {_f(tf['p90'])} ms ({tf['plans']} plans)")
    if r.get("host_mj_step_us"):
        print(describe(r["host_mj_step_us"]) + ", before the stack started")
    if r.get("planner_isolated_after"):
        print(f"after the stack: isolated median {_f(r['planner_isolated_after']['median'])} ms; "
              + describe(r["host_mj_step_us_after"]))


def main_bench_stack(args) -> int:
    r = bench_stack(args.duration, args.config, tuple(args.set), args.base_port,
                    isolated_ticks=args.isolated_ticks)
    print_stack_table(r)
    if args.json:
        write_json(r, args.json)
    return 0


def add_parser(bs, add_qp_option) -> None:
    b = bs.add_parser("stack", help="the supervised stack in realtime (recorder on) on a walk: CPU, rates, latency")
    b.add_argument("--duration", type=float, default=30.0, help="wall seconds of the walking profile")
    add_qp_option(b)
    b.add_argument("--base-port", type=int, default=None, help="override transport.base_port")
    b.add_argument("--isolated-ticks", type=int, default=150,
                   help="timed ticks of the planner alone in process (planner_isolated_tick_ms)")
    b.add_argument("--config", default=None)
    b.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    b.add_argument("--json", default=None, help="write the figures as JSON ('-' for stdout)")
    b.set_defaults(func=main_bench_stack)
