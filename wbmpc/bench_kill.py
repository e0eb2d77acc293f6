"""`wbmpc bench kill`: SIGKILL the planner of the supervised realtime stack, a few tries.

The stack (planner, interpolator, motor_sim, recorder under supervisord, as `wbmpc up` starts it)
runs in realtime. Each try: the robot stands (or walks at ``--walk`` m/s), the planner process is
killed with SIGKILL at a random time (``--seed``: the same lead-in times every run), the supervisor
restarts it, and this bench, as a tool session, times from the setpoints (the interpolator's
stream, whose connection the kill does not touch) and from the plans:

- ``hold``: kill -> the first setpoint of the full stance hold (the interpolator's hold with
  weight 1: ``fallback`` with PD gains, plan_seq -1), in simulated and in wall time; and from the
  start of the last plan the interpolator followed (``hold_after_last_plan_sim_s``, that plan named
  by the last setpoint before the full hold, ``followed_plan_seq``; usually the killed planner's
  last plan, ``last_plan_seq``). By design it is hold_after_s + hold_blend_s; less (but at least
  hold_after_s) when that plan came after the one before it had gone stale, because the blend
  counts only stale time and had begun (a slow tick on a loaded machine); the time from the kill is
  shorter when the plan was already old at the kill;
- ``new_plan``: kill -> the first plan of the restarted planner (its t0, simulated), and kill ->
  the first setpoint made from a new plan (``in_use``, simulated and wall);
- ``fell``: the plant's fall flag or a torso below ``FALL_HEIGHT_M`` from the kill until the
  check walk; ``speed_at_new_plan``: the planar base speed in the state the first new plan was
  solved from (did the robot stop during the hold);
- ``realtime_factor``: simulated over wall seconds from the kill to the end of the try (below 1: the machine could
  not keep the stack in real time, and every figure is of a slowed stack);
- ``walks_again``: after the restart, a walk command (``--walk``, or ``--check-vx`` for standing
  tries) for ``--check-s`` seconds; the base must move forward along its heading at least
  ``WALK_FRACTION`` of command x time.

Then a standing command and 2 s before the next try; a fallen robot is reset (a new episode).
The lead-in, the check walk and the pauses are simulated seconds (the stack runs slower than the
wall clock on a loaded machine; each wait is bounded at 20 x its length in wall time).
The simulated time of the kill is the newest state this session has seen at the kill (or the last
plan's t0, whichever is later): a lower bound, so the simulated figures are upper bounds by this
session's lag. Every wait is bounded (``--restart-timeout``); a try whose planner does not come
back ends the run.
"""
from __future__ import annotations

import collections
import dataclasses
import os
import random
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np

from shared.config import load_stack_config
from shared.errors import WbmpcError
from shared.messages import Plan, Setpoint
from wbmpc.bench_soak import FALL_HEIGHT_M, _Watch
from wbmpc.run import write_json
from wbmpc.stack import SERVICES, Stack, new_run_dir

WALK_FRACTION = 0.4        #: walks again: forward displacement >= this x command x check time


class _Tap:
    """Setpoints and plans as they arrive (raw bytes with the arrival time), kept only while armed;
    the newest plan always (its seq marks the old planner's last plan), and the ``RECENT_PLANS``
    before it (to find the plan the interpolator was following)."""

    RECENT_PLANS = 64

    def __init__(self, node):
        self._lock = threading.Lock()
        self.armed = False
        self.setpoints: list[tuple[float, bytes]] = []
        self.plans: list[tuple[float, bytes]] = []
        self.newest_plan: bytes | None = None
        self.newest_setpoint: bytes | None = None
        self.recent: collections.deque[bytes] = collections.deque(maxlen=self.RECENT_PLANS)
        t = node.topics
        node.subscribe_raw(t.setpoint, self._on_setpoint, direct=True)
        node.subscribe_raw(t.plan, self._on_plan, direct=True)

    def _on_setpoint(self, _key, data: bytes) -> None:
        self.newest_setpoint = data
        if self.armed:
            w = time.monotonic()
            with self._lock:
                self.setpoints.append((w, data))

    def _on_plan(self, _key, data: bytes) -> None:
        w = time.monotonic()
        with self._lock:
            self.newest_plan = data
            self.recent.append(data)
            if self.armed:
                self.plans.append((w, data))

    def arm(self) -> bytes | None:
        """Keep what arrives from now; the newest plan before (every later one is kept)."""
        with self._lock:
            self.setpoints.clear()
            self.plans.clear()
            self.armed = True
            return self.newest_plan

    def plan_start_ns(self, seq: int) -> int | None:
        """The start of the recent plan ``seq`` (the newest with that seq), None if not among them."""
        with self._lock:
            recent = list(self.recent)
        for data in reversed(recent):
            p = Plan.decode(data)
            if p.seq == seq:
                return p.t_start_ns
        return None

    def take(self) -> tuple[list, list]:
        """What arrived since the last take (setpoints, plans)."""
        with self._lock:
            sp, pl = self.setpoints, self.plans
            self.setpoints, self.plans = [], []
        return sp, pl


def _yaw(q: np.ndarray) -> float:
    w, x, y, z = q[3:7]
    return float(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


def _down(st) -> bool:
    return bool(st.fell or st.q[2] < FALL_HEIGHT_M)


def _median(xs):
    xs = [x for x in xs if x is not None]
    return float(np.median(xs)) if xs else None


class KillBench:
    """The stack, a tool session, a commander; ``run`` makes the tries."""

    def __init__(self, tries: int, walk: float, seed: int, base_port: int | None, config: str | None,
                 sets: tuple[str, ...], lead_s: tuple[float, float], check_vx: float, check_s: float,
                 restart_timeout_s: float, start_timeout_s: float, say):
        if tries < 1:
            raise WbmpcError(f"--tries {tries}: must be at least 1")
        if not 0 < lead_s[0] <= lead_s[1]:
            raise WbmpcError(f"--lead {lead_s[0]} {lead_s[1]}: need 0 < min <= max [s]")
        if not check_s > 1.0:
            raise WbmpcError(f"--check-s {check_s}: must be longer than 1 s")
        self.cfg = load_stack_config(config, sets=sets)
        if self.cfg.transport.acl:
            raise WbmpcError("bench kill: transport.acl is on; run it with the default (acl: false)")
        self.port = base_port if base_port is not None else self.cfg.transport.base_port
        lim = self.cfg.commands
        for name, v in (("--walk", walk), ("--check-vx", check_vx)):
            if not -lim.vx <= v <= lim.vx:
                raise WbmpcError(f"{name} {v}: outside the command limits +-{lim.vx} m/s")
        self.tries, self.walk, self.config, self.sets = tries, walk, config, sets
        self.check_vx = walk if walk != 0 else check_vx
        self.lead_s, self.check_s = lead_s, check_s
        self.restart_timeout_s, self.start_timeout_s = restart_timeout_s, start_timeout_s
        self.rng = random.Random(seed)
        self.seed = seed
        self.say = say

    # ------------------------------------------------------------------ helpers
    def _wait(self, what: str, cond, timeout: float, poll: float = 0.05):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            v = cond()
            if v:
                return v
            time.sleep(poll)
        raise WbmpcError(f"bench kill: {what} not within {timeout:.0f} s; logs in {self.run_dir / 'logs'}")

    def _sleep_sim(self, seconds: float) -> None:
        """Wait ``seconds`` of simulated time (the stack may run slower than the wall clock on a
        loaded machine), at most 20 x as long in wall time."""
        st = self.watch.state()
        if st is None:
            time.sleep(seconds)
            return
        until = st.t_ns + int(seconds * 1e9)
        deadline = time.monotonic() + 20 * seconds + 5
        while time.monotonic() < deadline:
            st = self.watch.state()
            if st is not None and (st.t_ns >= until or st.t_ns < until - int(seconds * 1e9)):
                return                               # there, or the clock went back (a reset)
            time.sleep(0.01)

    def _on_plans(self) -> bool:
        """The interpolator follows plans: its diag says so, and so does its newest setpoint (the
        diag may be a diag period old)."""
        st = self.watch.state()
        d = self.watch.diag.get("interpolator", {})
        if st is None or d.get("mode") != "plan" or self.tap.newest_setpoint is None:
            return False
        sp = Setpoint.decode(self.tap.newest_setpoint)
        return sp.plan_seq >= 0 and not sp.fallback

    def _reset(self) -> None:
        from wbmpc.status import DiagReader, send_reset
        self.say("    the robot is down: reset (a new episode)")
        cfg = dataclasses.replace(self.cfg, transport=dataclasses.replace(self.cfg.transport, base_port=self.port))
        with DiagReader(cfg) as r:
            send_reset(r)
        self._wait("plans after the reset", self._on_plans, self.restart_timeout_s)
        self._sleep_sim(1.0)

    # ------------------------------------------------------------------ one try
    def one_try(self, k: int) -> dict:
        watch, tap, cmd = self.watch, self.tap, self.cmd
        lead = self.rng.uniform(*self.lead_s)
        st = watch.state()
        if st is None or _down(st):
            self._reset()
        cmd.velocity(self.walk, 0.0, 0.0)
        pid = self.stack.pid("planner")           # before the lead-in: supervisorctl can be slow
        self._sleep_sim(lead)
        row: dict = {"try": k, "walk_vx": self.walk, "lead_s": round(lead, 3), "planner_pid": pid}
        deadline = time.monotonic() + 10.0          # a starved interpolator may be holding: wait for plans
        while not (self._on_plans() and self.tap.newest_plan is not None) and time.monotonic() < deadline:
            time.sleep(0.02)
        st = watch.state()
        if st is None or _down(st) or not self._on_plans():
            row.update(skipped=True, why="the robot was down before the kill" if st is not None and _down(st)
                       else "the interpolator was not on plans before the kill (within 10 s)")
            return row
        old = Plan.decode(tap.arm())
        os.kill(pid, signal.SIGKILL)
        w_kill = time.monotonic()
        st = watch.state()
        t_kill = max(st.t_ns, old.t_ns)
        row.update(kill_sim_s=round(t_kill * 1e-9, 3), speed_at_kill=float(np.hypot(*st.v[:2])))
        self._kill_at = (w_kill, t_kill)
        self.say(f"  try {k}: {'walking ' + format(self.walk, '.2f') + ' m/s' if self.walk else 'standing'}, "
                 f"SIGKILL to planner pid {pid} {lead:.2f} s after the command (sim {t_kill * 1e-9:.2f} s)")
        hold = in_use = new_plan = None
        last_old = old
        followed = None                               # plan_seq of the last setpoint before the hold
        fell_at = None
        min_h = float(st.q[2])
        deadline = w_kill + self.restart_timeout_s
        while time.monotonic() < deadline:
            sps, pls = tap.take()
            for w, data in sps:
                sp = Setpoint.decode(data)
                if hold is None and sp.fallback and sp.kp.max() > 0 and sp.plan_seq < 0:
                    hold = (w, sp.t_ns)
                    followed_start = None if followed is None else tap.plan_start_ns(followed)
                elif hold is None and sp.plan_seq >= 0:
                    followed = sp.plan_seq
                elif hold is not None and in_use is None and sp.plan_seq >= 0 and not sp.fallback:
                    in_use = (w, sp.t_ns, sp.plan_seq)
            for w, data in pls:
                if new_plan is None:
                    p = Plan.decode(data)
                    if p.seq <= old.seq:                  # a restarted planner counts from 0
                        new_plan = (w, p.t_ns, float(np.hypot(*p.v[0, :2])), p.seq)
                    elif p.seq > last_old.seq:            # the killed planner's, still in flight
                        last_old = p
            st = watch.state()
            min_h = min(min_h, float(st.q[2]))
            if fell_at is None and _down(st):
                fell_at = st.t_ns
            if in_use is not None or (new_plan is not None and fell_at is not None):
                break
            time.sleep(0.02)
        tap.armed = False
        row["fell"] = fell_at is not None
        row["last_plan_seq"] = last_old.seq
        row["fell_after_kill_sim_s"] = None if fell_at is None else round((fell_at - t_kill) * 1e-9, 3)
        if hold is not None:
            row["hold_sim_s"] = round((hold[1] - t_kill) * 1e-9, 4)
            start = last_old.t_start_ns if followed_start is None else followed_start
            row["hold_after_last_plan_sim_s"] = round((hold[1] - start) * 1e-9, 4)
            row["followed_plan_seq"] = followed
            row["hold_wall_s"] = round(hold[0] - w_kill, 4)
        if new_plan is not None:
            row["new_plan_t0_sim_s"] = round((new_plan[1] - t_kill) * 1e-9, 3)
            row["new_plan_arrival_wall_s"] = round(new_plan[0] - w_kill, 3)
            row["speed_at_new_plan"] = round(new_plan[2], 3)
        if in_use is not None:
            row["in_use_sim_s"] = round((in_use[1] - t_kill) * 1e-9, 3)
            row["in_use_wall_s"] = round(in_use[0] - w_kill, 3)
        if new_plan is None and in_use is None:
            row["restarted"] = False
            return row
        row["restarted"] = True
        try:
            row["new_planner_pid"] = self.stack.pid("planner")
        except WbmpcError:
            row["new_planner_pid"] = None
        if not row["fell"]:
            self._sleep_sim(0.5)                     # the resume blend, the planner settling
            st = watch.state()
            min_h = min(min_h, float(st.q[2]))
            if _down(st):
                row["fell"] = True
                row["fell_after_kill_sim_s"] = round((st.t_ns - t_kill) * 1e-9, 3)
        row["min_height_m"] = round(min_h, 3)
        if row["fell"]:
            row["walks_again"] = None
            return row
        # the restarted planner knows no command: walk on command and see the base move forward
        st0 = watch.state()
        cmd.velocity(self.check_vx, 0.0, 0.0)
        self._sleep_sim(self.check_s)
        st1 = watch.state()
        yaw = _yaw(st0.q)
        dx = float(np.dot(st1.q[:2] - st0.q[:2], [np.cos(yaw), np.sin(yaw)]))
        sim = (st1.t_ns - st0.t_ns) * 1e-9
        need = WALK_FRACTION * self.check_vx * sim
        row.update(check_vx=self.check_vx, check_sim_s=round(sim, 3), check_dx_m=round(dx, 3),
                   walks_again=bool(not _down(st1) and (dx >= need if self.check_vx > 0 else dx <= need)))
        if _down(st1):
            row["fell_in_check"] = True
        cmd.velocity(0.0, 0.0, 0.0)
        self._sleep_sim(2.0)                         # stop before the next try
        return row

    # ------------------------------------------------------------------ the run
    def run(self) -> dict:
        from services.commander.api import Commander
        from shared.transport import Node

        self.run_dir = new_run_dir("bench-kill")
        self.stack = Stack(self.run_dir, config=self.config, mode="realtime", seed=self.cfg.seed,
                           base_port=self.port, sets=self.sets)
        out: dict = {"tries": self.tries, "walk_vx": self.walk, "seed": self.seed,
                     "lead_s": list(self.lead_s), "check_vx": self.check_vx, "check_s": self.check_s,
                     "qp_backend": self.cfg.planner.nmpc.qp_backend, "mode": "realtime",
                     "transport": "zenoh", "supervised": True, "run_dir": str(self.run_dir),
                     "hold_after_s": self.cfg.interpolator.hold_after_s,
                     "hold_blend_s": self.cfg.interpolator.hold_blend_s}
        self.say(f"bench kill: {self.tries} tries, {'walking ' + str(self.walk) + ' m/s' if self.walk else 'standing'}"
                 f", seed {self.seed}; stack (realtime, supervised) in {self.run_dir}")
        node = self.cmd = None
        rows: list[dict] = []
        try:
            self.stack.up(timeout=self.start_timeout_s)
            node = Node(dataclasses.replace(self.cfg.transport, base_port=self.port), None)
            self.watch = _Watch(node)
            self.tap = _Tap(node)
            missing = node.wait_alive(set(SERVICES), timeout=self.start_timeout_s)
            if missing:
                raise WbmpcError(f"services not reachable over Zenoh: {sorted(missing)}; see {self.run_dir / 'logs'}")
            self._wait("the interpolator on plans", self._on_plans, self.start_timeout_s, poll=0.1)
            self._wait("a plan", lambda: self.tap.newest_plan is not None, self.start_timeout_s)
            self.cmd = Commander(self.config, base_port=self.port, connect_timeout=20.0)
            self._sleep_sim(1.0)
            for k in range(1, self.tries + 1):
                self._kill_at = None
                try:
                    row = self.one_try(k)
                    st1 = self.watch.state()
                    if self._kill_at is not None and st1 is not None and st1.t_ns > self._kill_at[1]:
                        w, t = self._kill_at
                        row["realtime_factor"] = round((st1.t_ns - t) * 1e-9 / (time.monotonic() - w), 3)
                except WbmpcError as e:              # a wait ran out: keep what was measured
                    rows.append({"try": k, "skipped": True, "why": str(e)})
                    self.say(f"    try {k}: {e}; no further tries")
                    break
                rows.append(row)
                self.say("    " + _row_text(row))
                if row.get("restarted") is False:
                    self.say("    the planner did not come back: no further tries")
                    break
        finally:
            if self.cmd is not None:
                self.cmd.close()
            if node is not None:
                node.close()
            self.say("stopping the stack ...")
            self.stack.down()
        out["rows"] = rows
        out.update(summarize(rows))
        return out


def summarize(rows: list[dict]) -> dict:
    """Counts and medians over the tries that were made (not skipped)."""
    made = [r for r in rows if not r.get("skipped")]
    return {"made": len(made), "skipped": len(rows) - len(made),
            "stayed_up": sum(1 for r in made if r.get("fell") is False),
            "restarted": sum(1 for r in made if r.get("restarted")),
            "walked_again": sum(1 for r in made if r.get("walks_again")),
            "median": {key: _median([r.get(key) for r in made])
                       for key in ("hold_sim_s", "hold_wall_s", "hold_after_last_plan_sim_s", "new_plan_t0_sim_s", "in_use_sim_s",
                                   "in_use_wall_s", "speed_at_new_plan", "realtime_factor")}}


def _f(x, fmt: str) -> str:
    return "-" if x is None else fmt.format(x)


def _row_text(r: dict) -> str:
    if r.get("skipped"):
        return f"try {r['try']}: skipped ({r['why']})"
    return (f"try {r['try']}: hold {_f(r.get('hold_sim_s'), '{:.3f}')} s sim / {_f(r.get('hold_wall_s'), '{:.3f}')} s wall, "
            f"new plan t0 {_f(r.get('new_plan_t0_sim_s'), '{:.2f}')} s sim, in use {_f(r.get('in_use_sim_s'), '{:.2f}')} s sim "
            f"/ {_f(r.get('in_use_wall_s'), '{:.2f}')} s wall, fell {r.get('fell')}, walks again {r.get('walks_again')}")


def print_table(r: dict) -> None:
    print(f"bench kill: SIGKILL to the planner, {r['made']} tries "
          f"({'walking ' + format(r['walk_vx'], '.2f') + ' m/s' if r['walk_vx'] else 'standing'}), realtime, "
          f"supervised, Zenoh, QP backend {r['qp_backend']}; hold after {r['hold_after_s']} s + blend {r['hold_blend_s']} s")
    print("times from the kill: to the full hold, to the restarted planner's first plan (its t0) and to "
          "the first setpoint from a new plan")
    print(f"{'try':>3} {'lead [s]':>8} {'hold sim':>9} {'hold wall':>9} {'plan t0 sim':>11} {'in use sim':>10} "
          f"{'in use wall':>11} {'v at plan':>9} {'fell':>5} {'walks (dx m)':>13} {'RTF':>6}")
    for row in r["rows"]:
        if row.get("skipped"):
            print(f"{row['try']:>3} skipped: {row['why']}")
            continue
        walks = "-" if row.get("walks_again") is None else f"{row['walks_again']!s:>5} ({row.get('check_dx_m', 0):.2f})"
        print(f"{row['try']:>3} {row['lead_s']:8.2f} {_f(row.get('hold_sim_s'), '{:9.3f}'):>9} "
              f"{_f(row.get('hold_wall_s'), '{:9.3f}'):>9} {_f(row.get('new_plan_t0_sim_s'), '{:11.2f}'):>11} "
              f"{_f(row.get('in_use_sim_s'), '{:10.2f}'):>10} {_f(row.get('in_use_wall_s'), '{:11.2f}'):>11} "
              f"{_f(row.get('speed_at_new_plan'), '{:9.2f}'):>9} {row.get('fell')!s:>5} {walks:>13} "
              f"{_f(row.get('realtime_factor'), '{:6.2f}'):>6}")
    m = r["median"]
    print(f"median: hold {_f(m['hold_sim_s'], '{:.3f}')} s sim / {_f(m['hold_wall_s'], '{:.3f}')} s wall "
          f"({_f(m['hold_after_last_plan_sim_s'], '{:.3f}')} s sim after the start of the plan followed last); first new plan "
          f"t0 {_f(m['new_plan_t0_sim_s'], '{:.2f}')} s sim; in use {_f(m['in_use_sim_s'], '{:.2f}')} s sim / "
          f"{_f(m['in_use_wall_s'], '{:.2f}')} s wall; base speed at the new plan {_f(m['speed_at_new_plan'], '{:.2f}')} m/s; "
          f"real-time factor {_f(m['realtime_factor'], '{:.2f}')} (simulated / wall seconds from the kill to the end of a try)")
    print(f"stayed up in {r['stayed_up']} of {r['made']}; planner back in {r['restarted']} of {r['made']}; "
          f"walked again in {r['walked_again']} of {r['made']} (forward >= {WALK_FRACTION} x {r['check_vx']} m/s "
          f"x {r['check_s']} s)")


def main_bench_kill(args) -> int:
    say = lambda m: print(m, file=sys.stderr, flush=True)   # noqa: E731
    bench = KillBench(args.tries, args.walk, args.seed, args.base_port, args.config, tuple(args.set),
                      tuple(args.lead), args.check_vx, args.check_s, args.restart_timeout,
                      args.start_timeout, say)
    r = bench.run()
    print_table(r)
    if args.json:
        write_json(r, args.json)
    else:
        write_json(r, str(Path(r["run_dir"]) / "bench-kill.json"))
    return 0


def add_parser(bs) -> None:
    """Add ``kill`` to the ``wbmpc bench`` subparsers."""
    from services.planner.options import add_qp_option
    b = bs.add_parser("kill", help="SIGKILL the planner of the supervised realtime stack: hold, restart, "
                                   "falls, walking again")
    b.add_argument("--tries", type=int, default=5)
    b.add_argument("--walk", type=float, default=0.0, metavar="VX",
                   help="walk at VX m/s when the planner is killed (default 0: standing)")
    b.add_argument("--seed", type=int, default=0, help="seeds the kill times")
    b.add_argument("--lead", type=float, nargs=2, default=[2.0, 4.0], metavar=("MIN", "MAX"),
                   help="the kill comes uniformly MIN..MAX simulated seconds after the try's command")
    b.add_argument("--check-vx", type=float, default=0.3,
                   help="after the restart of a standing try, walk at this [m/s] (walking tries: --walk)")
    b.add_argument("--check-s", type=float, default=3.0, help="simulated seconds of that walk")
    b.add_argument("--restart-timeout", type=float, default=60.0,
                   help="wall seconds to wait for the restarted planner's plans")
    b.add_argument("--start-timeout", type=float, default=120.0, help="wall seconds for the stack to start")
    b.add_argument("--base-port", type=int, default=None)
    b.add_argument("--config", default=None)
    add_qp_option(b)
    b.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    b.add_argument("--json", default=None, help="figures as JSON ('-' for stdout; default runs/<id>/bench-kill.json)")
    b.set_defaults(func=main_bench_kill)
