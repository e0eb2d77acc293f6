"""Faults on loopback: process deaths under the supervisor, message faults through the fault shim,
lockstep timeouts, overload, clean shutdown. Each test prints the figures it measured (pytest -s).

Realtime runs are paced by the wall clock, so the figures depend on the machine; the assertions are
on behaviour (what happens, in which order, within which simulated-time bound) with wide wall-clock
margins.
"""
from __future__ import annotations

import ast
import bisect
import dataclasses
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import rerun.chunk as rrc

from services.interpolator.core import evaluate
from shared.config import load_stack_config, state_every_ticks
from shared.errors import MessageError
from shared.messages import Control, decode
from shared import transport
from shared.transport import Node
from wbmpc.stack import Stack

from conftest import free_base_port

pytestmark = pytest.mark.slow
REPO = Path(__file__).resolve().parent.parent
CFG = load_stack_config()
HORIZON_S = CFG.planner.horizon_s
SERVICES = ("planner", "interpolator", "motor_sim", "recorder")
FAULT_NS = "faults/humanoid"          # shim outputs: outside wbmpc/humanoid/**, not recorded


def figure(name: str, **values) -> None:
    """One line of measured figures for the lead's collection (pytest -s)."""
    def fmt(v):
        if isinstance(v, float):
            return f"{v:.2e}" if 0 < abs(v) < 1e-3 else f"{v:.3f}"
        return str(v)
    text = "  ".join(f"{k}={fmt(v)}" for k, v in values.items())
    print(f"\nFIGURE {name}: {text}", flush=True)


# ----------------------------------------------------------------------------- helpers
_EXTRA_CONNECT: list[str] = []


@pytest.fixture(autouse=True)
def tool_sessions(monkeypatch):
    """This test process's tool sessions (the Tap) retry lost connections every 0.1 s (Zenoh's
    default is 1 s growing to 4 s: a tool listens nowhere, so it sees a restarted service only
    once it has reconnected, and the wall-clock figures would measure that retry period), and
    also connect to the endpoints in _EXTRA_CONNECT (fault shims started with --listen: tools do
    not hear each other otherwise)."""
    default = transport.zenoh_config

    def tool(cfg, service):
        zc = default(cfg, service)
        if service is None:
            zc.insert_json5("connect/retry", json.dumps(
                {"period_init_ms": 100, "period_max_ms": 100, "period_increase_factor": 1.0}))
            eps = json.loads(zc.get_json("connect/endpoints")) + _EXTRA_CONNECT
            zc.insert_json5("connect/endpoints", json.dumps(eps))
        return zc
    monkeypatch.setattr(transport, "zenoh_config", tool)


class Tap:
    """A tool session that keeps every state, plan, setpoint and diag with its arrival time.

    The Zenoh callback only stores the bytes (decoded on first use), so that this observer keeps
    up; still, its arrival times include its own latency on a loaded machine."""

    def __init__(self, base_port: int, connect: tuple[str, ...] = (), **extra_keys: str):
        _EXTRA_CONNECT[:] = connect
        try:
            self.node = Node(dataclasses.replace(CFG.transport, base_port=base_port), None)
        finally:
            _EXTRA_CONNECT.clear()
        t = self.node.topics
        keys = {"state": t.state, "plan": t.plan, "setpoint": t.setpoint, "diag": t.diag_all,
                **extra_keys}
        self._raw: dict[str, list] = {name: [] for name in keys}
        self._walls: dict[str, list] = {name: [] for name in keys}
        self._done: dict[str, list] = {name: [] for name in keys}   # decoded prefix
        self._lock = threading.Lock()
        for name, key in keys.items():
            self.node.subscribe_raw(key, lambda _k, data, name=name: self._on(name, data))

    def _on(self, name: str, data: bytes) -> None:
        w = time.monotonic()
        with self._lock:
            self._walls[name].append(w)
            self._raw[name].append(data)

    def since(self, name: str, wall: float = 0.0) -> list:
        """(arrival, message) of ``name`` that arrived at or after ``wall``, in arrival order."""
        with self._lock:
            walls, raw = self._walls[name], self._raw[name][len(self._done[name]):]
            i = bisect.bisect_left(walls, wall)
        done = self._done[name]
        for data in raw:
            try:
                msg = decode(data)
            except MessageError:
                msg = None
            done.append((walls[len(done)], msg))
        return [x for x in done[i:] if x[1] is not None]

    def diag(self, service: str, wall: float = 0.0) -> dict | None:
        """Latest diag values of ``service`` received after ``wall``."""
        for w, d in reversed(self.since("diag", wall)):
            if d.service == service:
                return d.values
        return None

    def sim_t(self) -> int:
        """Newest simulated time seen in a state (-1 before the first)."""
        with self._lock:
            data = self._raw["state"][-1] if self._raw["state"] else None
        return decode(data).t_ns if data is not None else -1

    def start(self, duration_s: float = 0.0) -> None:
        t = self.node.topics
        assert self.node.wait_matching(t.control, 20), "motor_sim does not listen to control"
        self.node.put(t.control, Control(seq=self.node.next_seq(t.control), t_ns=time.time_ns(),
                                         action="start", duration_s=duration_s))

    def close(self) -> None:
        self.node.close()


def wait(pred, timeout: float, what: str, period: float = 0.02):
    """Poll ``pred`` until it returns something truthy; that value, or an AssertionError."""
    deadline = time.monotonic() + timeout
    while True:
        v = pred()
        if v:
            return v
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(period)


def fresh(tap: "Tap", service: str, after: float | None = None, timeout: float = 5.0) -> dict:
    """Diag values of ``service`` received after ``after`` (default: now)."""
    after = time.monotonic() if after is None else after
    return wait(lambda: tap.diag(service, after), timeout, f"a diag from {service}")


def first(items, pred):
    return next((x for x in items if pred(x)), None)


# these tests are about the stack's plumbing: the planner runs static balance (fast to start and to
# restart) unless a test sets planner.mode=nmpc itself (the overload test does)
STATIC = ("--set", "planner.mode=static")


@pytest.fixture
def stacks(tmp_path):
    """stacks(name, **Stack kwargs): a realtime supervised stack; every one is stopped at teardown."""
    made: list[Stack] = []

    def make(name: str, base_port: int, **kw) -> Stack:
        d = tmp_path / name
        (d / "logs").mkdir(parents=True)
        kw["sets"] = (*STATIC[1::2], *kw.get("sets", ()))     # later sets win
        st = Stack(d, mode="realtime", base_port=base_port, **kw)
        made.append(st)
        return st
    yield make
    for st in made:
        st.down(timeout=30)


def up_and_start(stack: Stack, tap: Tap, min_sim_s: float = 1.5) -> None:
    stack.up()
    assert not tap.node.wait_alive(set(SERVICES), 30), f"not all alive; logs in {stack.run_dir}"
    tap.start()
    wait(lambda: tap.sim_t() >= min_sim_s * 1e9, 30, f"{min_sim_s} s of simulated time")


def run_timed(stack: Stack, tap: Tap, duration_s: float) -> dict:
    """Start ``stack`` (``wait_start``), run its clock for ``duration_s`` and return motor_sim's first
    diag that says it is done."""
    stack.up()
    assert not tap.node.wait_alive(set(SERVICES), 30), f"not all alive; logs in {stack.run_dir}"
    tap.start(duration_s=duration_s)
    return wait(lambda: (d := tap.diag("motor_sim")) is not None and d["done"] and d, 30, "motor_sim done")


def service(procs, module: str, base_port: int, logdir: Path, *args: str, mode: str = "realtime",
            log_name: str | None = None):
    """``python -m services.<module> --mode M --base-port P args`` (stopped by PID by the procs
    fixture), output in logdir/<log_name or module>.log."""
    log = logdir / f"{log_name or module}.log"
    with open(log, "wb") as f:
        p = procs.start([sys.executable, "-m", f"services.{module}", "--mode", mode,
                         "--base-port", str(base_port), *STATIC, *args],
                        cwd=REPO, stdout=f, stderr=subprocess.STDOUT)
    p.log = log
    return p


def assert_alive(tap: Tap, logdir: Path, services: set[str], timeout: float) -> None:
    """Every one of ``services`` (started with service()) is alive within ``timeout``; otherwise
    fail with the end of each missing service's log."""
    missing = tap.node.wait_alive(services, timeout)
    logs = {s: (logdir / f"{s}.log").read_text(errors="replace")[-1500:] for s in sorted(missing)}
    assert not missing, f"not alive within {timeout} s: {sorted(missing)}; logs: {logs}"


def free_port() -> int:
    """A free port below the ephemeral range (conftest.free_base_port says why)."""
    return free_base_port()


def shim(procs, base_port: int, logdir: Path, name: str, src: str, *faults: str, mode="realtime"):
    """A fault shim republishing the stack key ``src`` on faults/humanoid/<src>; it listens on
    ``p.endpoint`` for the Tap."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    p = service(procs, "faultshim", base_port, logdir, "--name", name, "--from", src,
                "--to", f"{FAULT_NS}/{src}", "--listen", ep, *faults, mode=mode, log_name=name)
    p.endpoint = ep
    return p


def stop(p, timeout: float = 15) -> int:
    p.send_signal(signal.SIGTERM)
    return p.wait(timeout)


def shim_counts(p) -> dict:
    """The final counters a stopped fault shim logged."""
    m = re.search(r"stopped: (\{.*\})", p.log.read_text())
    assert m, p.log.read_text()[-2000:]
    return ast.literal_eval(m.group(1))


def read_rrd(path: Path) -> dict[str, list]:
    """entity -> [(sim_time ns, record batch row dict)] of every non-static row."""
    store = rrc.RrdReader(path).stream().collect()
    out: dict[str, list] = {}
    for ch in store.stream():
        rb = ch.to_record_batch()
        if ch.is_static or "sim_time" not in rb.schema.names:
            continue
        t = rb.column("sim_time").cast("int64").to_pylist()
        cols = {n: rb.column(n).to_pylist() for n in rb.schema.names
                if n.startswith(("Scalars:", "TextLog:"))}
        rows = out.setdefault(ch.entity_path, [])
        for i, ti in enumerate(t):
            rows.append((ti, {n: c[i] for n, c in cols.items()}))
    for rows in out.values():
        rows.sort(key=lambda r: r[0])
    return out


def service_log(stack: Stack, name: str) -> str:
    return (stack.run_dir / "logs" / f"{name}.log").read_text(errors="replace")


# ----------------------------------------------------------------------------- process deaths
@pytest.mark.timeout(90)
def test_planner_killed_interpolator_holds_the_stance_robot_stays_up_then_resyncs(stacks, base_port):
    stack = stacks("planner_kill", base_port, wait_start=True)
    tap = Tap(base_port)
    try:
        up_and_start(stack, tap, 2.0)
        pids = {s: stack.pid(s) for s in SERVICES}
        wait(lambda: fresh(tap, "interpolator")["fallback"] is False, 10, "no fallback before the kill")
        os.kill(pids["planner"], signal.SIGKILL)
        w_kill, t_kill = time.monotonic(), tap.sim_t()
        w_new = w_kill + 0.5            # the restarted planner takes > 1 s to come up
        w_fb, sp_fb = wait(lambda: first(tap.since("setpoint", w_kill), lambda x: x[1].fallback), 30,
                           "the stance hold")
        w_plan, plan = wait(lambda: first(tap.since("plan", w_new), lambda x: True), 30,
                            "a plan from the restarted planner")
        w_back, sp_back = wait(lambda: first(tap.since("setpoint", w_fb), lambda x: not x[1].fallback),
                               10, "leaving the fallback")
        wait(lambda: (tap.diag("interpolator", w_back + 0.05) or {}).get("fallback") is False, 5,
             "the interpolator's diag saying it left the fallback")
        new_pids = {s: stack.pid(s) for s in SERVICES}
        states = {m.t_ns: m for _, m in tap.since("state")}
    finally:
        tap.close()
    # the killed planner's plans and the restarted one's, told apart by seq (a restarted planner
    # counts from 0), not by arrival time (this observer's clock lags on a loaded machine)
    arrived = tap.since("plan")
    i_new = next((i for i in range(1, len(arrived)) if arrived[i][1].seq <= arrived[i - 1][1].seq), len(arrived))
    old, restarted = arrived[:i_new], arrived[i_new:]
    assert old and restarted and all(w >= w_new for w, _ in restarted)
    assert all(w < w_kill + 0.5 for w, _ in old)          # nothing from the killed planner after the kill
    new_plans = {m.seq: m for w, m in restarted}
    old_plans = {m.seq: m for _, m in old}
    last_t0 = max(p.t_ns for _, p in old)
    # Sim time of the kill: at least the newest state seen here and the last plan's t0 (this
    # observer lags a little), so fb_sim is an upper bound of the true kill-to-fallback time.
    t_kill = max(t_kill, last_t0)
    w_diag = first(tap.since("diag", w_kill),
                   lambda x: x[1].service == "interpolator" and x[1].values["fallback"])[0]
    fb_sim = (sp_fb.t_ns - t_kill) * 1e-9
    # the plan the interpolator followed last: named by the last setpoint before the hold (a blend's)
    before = [m for _, m in tap.since("setpoint", w_kill) if m.t_ns < sp_fb.t_ns and m.plan_seq >= 0]
    followed = old_plans[before[-1].plan_seq] if before else old[-1][1]
    figure("planner_kill", fallback_after_kill_sim_s_at_most=fb_sim,
           fallback_after_last_plan_t0_sim_s=(sp_fb.t_ns - last_t0) * 1e-9,
           fallback_after_followed_plan_start_sim_s=(sp_fb.t_ns - followed.t_start_ns) * 1e-9,
           fallback_after_wall_s=w_fb - w_kill, diag_fallback_after_wall_s=w_diag - w_kill,
           first_new_plan_after_wall_s=w_plan - w_kill, fallback_left_after_wall_s=w_back - w_kill,
           fallback_sim_s=(sp_back.t_ns - sp_fb.t_ns) * 1e-9)
    # the plan followed last is followed until it is hold_after_s old, then blended over
    # hold_blend_s into the stance hold (+ the states an interpolator starved of CPU skips: up to a
    # few tens of ms on a loaded 2-core machine); sooner, but not before hold_after_s, when that
    # plan came after the one before had gone stale (the blend counts stale time only and had
    # begun); the robot stays up through the outage
    ic = CFG.interpolator
    hold_s = ic.hold_after_s + ic.hold_blend_s
    start = followed.t_start_ns
    assert start + ic.hold_after_s * 1e9 - 1e6 <= sp_fb.t_ns <= start + (hold_s + 0.1) * 1e9
    assert fb_sim <= hold_s + 0.1
    assert not [t for t, m in states.items() if m.fell], "the robot fell during the outage"
    assert new_pids["planner"] != pids["planner"]
    for s in ("interpolator", "motor_sim", "recorder"):
        assert new_pids[s] == pids[s], s
    # resync: the interpolator leaves the fallback on a plan of the restarted planner, solved
    # from the measured state at its t0 (static balance keeps the measured base position)
    assert sp_back.plan_seq in new_plans
    for p in (plan, new_plans[sp_back.plan_seq]):
        assert p.t_ns > t_kill
        np.testing.assert_allclose(p.q[0, :3], states[p.t_ns].q[:3], atol=1e-12)
    assert w_diag < w_back


@pytest.mark.timeout(120)
def test_interpolator_and_motor_sim_restart_others_survive_and_report_the_gaps(stacks, base_port):
    stack = stacks("restarts", base_port, wait_start=True)
    tap = Tap(base_port)
    try:
        up_and_start(stack, tap, 1.5)
        pids = {s: stack.pid(s) for s in SERVICES}

        # --- interpolator: motor_sim times out on setpoints, damps, and takes the new ones
        n_sp = len(tap.since("setpoint"))
        timeouts_0 = fresh(tap, "motor_sim")["setpoint_timeouts"]
        os.kill(pids["interpolator"], signal.SIGKILL)
        w_kill = time.monotonic()
        # the counter, not the instantaneous flag: a fast restart can end the fallback between
        # two diags (0.2 s apart)
        d_fb = wait(lambda: (d := tap.diag("motor_sim", w_kill)) and d["setpoint_timeouts"] > timeouts_0
                    and d, 10, "motor_sim's setpoint-timeout fallback")
        w_fb = time.monotonic()
        w_sp, sp = wait(lambda: first(tap.since("setpoint", w_kill), lambda x: x[1].seq < n_sp // 2),
                        30, "setpoints from the restarted interpolator")
        d_ms = wait(lambda: (d := tap.diag("motor_sim", w_sp + 0.05)) and not d["fallback"] and d, 10,
                    "motor_sim leaving its fallback")
        pids_1 = {s: stack.pid(s) for s in SERVICES}
        gap_sim = sp.t_ns - max(m.t_ns for w, m in tap.since("setpoint") if w < w_kill + 0.01)
        figure("interpolator_restart", setpoints_back_after_wall_s=w_sp - w_kill,
               motor_sim_fallback_after_wall_s=w_fb - w_kill, setpoint_gap_sim_s=gap_sim * 1e-9,
               setpoint_timeouts_before=timeouts_0, setpoint_timeouts=d_ms["setpoint_timeouts"],
               motor_sim_fallback_sim_s=d_ms["fallback_ticks"] * 1e-3)
        assert d_fb["setpoint_timeouts"] > timeouts_0
        assert d_ms["fallback_ticks"] > 0
        assert pids_1["interpolator"] != pids["interpolator"]
        for s in ("planner", "motor_sim", "recorder"):
            assert pids_1[s] == pids[s], s

        # --- motor_sim: a new clock from t = 0; interpolator and planner detect it and reset
        os.kill(pids["motor_sim"], signal.SIGKILL)
        w_kill2, t_kill2 = time.monotonic(), tap.sim_t()
        wait(lambda: stack.status().get("motor_sim") == "RUNNING" and stack.pid("motor_sim")
             != pids["motor_sim"], 30, "motor_sim restarted by the supervisor")
        assert not tap.node.wait_alive({"motor_sim"}, 20)

        def restarted_state():
            tap.start()                 # the restarted motor_sim waits for "start" (--wait-start)
            return first(tap.since("state", w_kill2), lambda x: x[1].t_ns < t_kill2)
        w_st, st0 = wait(restarted_state, 20, "states from the restarted motor_sim", period=0.3)
        w_pl, pl = wait(lambda: first(tap.since("plan", w_st), lambda x: x[1].t_ns < t_kill2), 10,
                        "a plan on the new clock")
        w_sp2, _ = wait(lambda: first(tap.since("setpoint", w_st), lambda x: not x[1].fallback
                                      and x[1].t_ns < t_kill2), 10, "setpoints on the new clock")
        d_ip = wait(lambda: (d := tap.diag("interpolator", w_sp2 + 0.05)) and d["clock_resets"] and d,
                    5, "the interpolator's clock reset in its diag")
        d_pl = wait(lambda: (d := tap.diag("planner", w_sp2 + 0.05)) and d["clock_resets"] and d,
                    5, "the planner's clock reset in its diag")
        time.sleep(1.0)
        fell = tap.since("state")[-1][1].fell
        pids_2 = {s: stack.pid(s) for s in SERVICES}
        figure("motor_sim_restart", states_back_after_wall_s=w_st - w_kill2,
               first_state_t_s=st0.t_ns * 1e-9, new_clock_plan_after_wall_s=w_pl - w_kill2,
               new_clock_setpoint_after_wall_s=w_sp2 - w_kill2,
               interpolator_state_gap_s=d_ip["state_gap_max_s"], interpolator_state_gaps=d_ip["state_gaps"],
               interpolator_clock_resets=d_ip["clock_resets"], planner_clock_resets=d_pl["clock_resets"],
               fell_after_restart=fell)
        assert st0.t_ns <= 5_000_000          # sim time restarted at 0 (first states may be skipped)
        assert d_ip["clock_resets"] == 1 and d_pl["clock_resets"] == 1
        assert d_ip["state_gaps"] >= 1 and d_ip["state_gap_max_s"] > 0.5
        assert not fell
        assert pids_2["motor_sim"] != pids["motor_sim"]
        for s in ("planner", "interpolator", "recorder"):
            assert pids_2[s] == pids_1[s], s
    finally:
        tap.close()
        stack.down()
    # --- the recording: readable, with its footer, and marks both gaps
    rrd = stack.rrd
    assert len(rrc.RrdReader(rrd).store()) > 0
    ents = read_rrd(rrd)
    for s in ("interpolator", "motor_sim"):      # appeared, gone, appeared again (, gone at down)
        alive = [r["Scalars:scalars"][0] for _, r in ents[f"/diag/{s}/alive"]]
        texts = [r["TextLog:text"][0] for _, r in ents[f"/diag/alive/{s}"]]
        assert alive.count(1.0) == 2 and alive.count(0.0) >= 1, (s, alive)
        assert sum("gone" in x for x in texts) >= 1 and sum(x.endswith("alive") for x in texts) == 2
    t_states = [t for t, _ in ents["/state/base_height"]]
    assert min(t_states) == 0 and max(t_states) >= t_kill2 - 50_000_000


# ----------------------------------------------------------------------------- message faults
@pytest.mark.timeout(120)
def test_message_faults_are_rejected_counted_and_late_plans_used_only_while_valid(procs, base_port,
                                                                                 tmp_path):
    P = base_port
    faults = ("--drop", "0.05", "--duplicate", "0.2", "--reorder", "0.2", "--truncate", "0.05",
              "--flip", "0.05")
    service(procs, "planner", P, tmp_path)
    # the plan-acceptance path itself: without the stance hold, which would take over from a plan
    # older than hold_after_s (the hold is tested in tests/test_hold.py and the planner-kill test)
    interp = service(procs, "interpolator", P, tmp_path, "--remap", f"plan={FAULT_NS}/plan",
                     "--set", "interpolator.hold=false")
    service(procs, "motor_sim", P, tmp_path, "--wait-start", "--remap", f"setpoint={FAULT_NS}/setpoint")
    sh_plan = shim(procs, P, tmp_path, "shim_plan", "plan", *faults, "--seed", "1")
    sh_sp = shim(procs, P, tmp_path, "shim_setpoint", "setpoint", *faults, "--seed", "2")
    tap = Tap(P, connect=(sh_plan.endpoint, sh_sp.endpoint))
    try:
        assert_alive(tap, tmp_path, {"planner", "interpolator", "motor_sim"}, 30)
        for name in ("shim_plan", "shim_setpoint"):
            wait(lambda: (tap.diag(name) or {}).get("matched"), 20, f"{name} connected")
        time.sleep(0.5)
        tap.start()
        wait(lambda: tap.sim_t() >= 2.5e9, 30, "2.5 s of simulated time")
        # --- phase 1: duplicates, reordering, drops and corruption on plans and setpoints
        d_ms = fresh(tap, "motor_sim")
        c_sp = fresh(tap, "shim_setpoint")
        assert stop(sh_plan) == 0
        w1 = time.monotonic()
        c_plan = shim_counts(sh_plan)
        # (its diags lag on a loaded machine: wait, bounded, until it has counted what was sent)
        d_ip = wait(lambda: (d := tap.diag("interpolator", w1 + 0.25)) and d["bad_dropped"] >= c_plan["corrupted_sent"]
                    and d, 10, "the interpolator's diag counting the corrupt plans sent")
        figure("message_faults", plans_in=c_plan["received"], plans_corrupted=c_plan["corrupted"],
               plans_corrupted_sent=c_plan["corrupted_sent"],
               plans_duplicated=c_plan["duplicated"], plans_reordered=c_plan["reordered"],
               ip_bad_dropped=d_ip["bad_dropped"], ip_plans_duplicate=d_ip["plans_duplicate"],
               ip_plans_rejected_old=d_ip["plans_rejected_old"],
               setpoints_in=c_sp["received"], setpoints_corrupted=c_sp["corrupted"],
               ms_bad_dropped=d_ms["bad_dropped"], ms_setpoints_duplicate=d_ms["setpoints_duplicate"],
               ms_setpoints_old=d_ms["setpoints_old"], ms_setpoint_timeouts=d_ms["setpoint_timeouts"],
               ip_fallback_ticks=d_ip["fallback_ticks"], ip_ticks=d_ip["ticks"])
        # every corrupt copy published is caught (a copy still held back when the shim stops is not sent)
        assert d_ip["bad_dropped"] == c_plan["corrupted_sent"] > 0
        assert c_plan["corrupted"] - c_plan["corrupted_sent"] <= 1 + c_plan["queued"]
        assert d_ip["plans_duplicate"] > 0 and d_ip["plans_rejected_old"] > 0
        assert d_ms["setpoints_duplicate"] > 0 and d_ms["setpoints_old"] > 0
        assert d_ms["bad_dropped"] > 0
        # --- phase 2: plans 0.3 s late (wall clock): used, at their own age, inside the horizon
        wait(lambda: first(tap.since("setpoint", w1), lambda x: x[1].fallback), 10,
             "the fallback once the last plan has expired")
        w2 = time.monotonic()
        sh_late = shim(procs, P, tmp_path, "shim_late", "plan", "--delay", "0.3")
        w2b = wait(lambda: first(tap.since("setpoint", w2), lambda x: not x[1].fallback), 20,
                   "setpoints from the late plans")[0]
        time.sleep(2.0)
        assert stop(sh_late) == 0
        w3 = time.monotonic()
        # --- phase 3: plans 2 s late (wall): older than the horizon when they arrive: never used
        shim(procs, P, tmp_path, "shim_expired", "plan", "--delay", "2.0")
        d_exp = wait(lambda: (d := tap.diag("interpolator", w3)) and d["plans_expired"] >= 20 and d,
                     20, "expired plans counted")
        w_exp = time.monotonic()
        time.sleep(0.5)
        w4 = time.monotonic()
        assert interp.poll() is None
        assert stop(sh_sp) == 0
        w5 = time.monotonic()
        c_sp_end = shim_counts(sh_sp)
        d_ms_end = wait(lambda: (d := tap.diag("motor_sim", w5 + 0.25)) and d["bad_dropped"] >= c_sp_end["corrupted_sent"]
                        and d, 10, "motor_sim's diag counting the corrupt setpoints sent")
    finally:
        tap.close()
    plans = {m.seq: m for _, m in tap.since("plan")}
    sps = tap.since("setpoint")
    ages = [(w, (m.t_ns - plans[m.plan_seq].t_start_ns) * 1e-9) for w, m in sps if not m.fallback]
    late = [a for w, a in ages if w2 <= w < w3]
    phase2 = [m for w, m in sps if w2b <= w < w3]
    phase3 = [(w, m) for w, m in sps if w3 <= w < w4]
    i_fb = next(i for i, (_, m) in enumerate(phase3) if m.fallback)   # the phase-2 plan expired
    figure("late_plans", phase2_median_age_s=float(np.median(late)), phase2_min_age_s=min(late),
           phase2_fallback_fraction=sum(m.fallback for m in phase2) / len(phase2),
           phase3_plans_expired=d_exp["plans_expired"],
           phase3_fallback_after_last_plan_s=(w4 - phase3[i_fb][0]),
           max_age_used_s=max(a for _, a in ages))
    assert all(0.0 <= a <= HORIZON_S for _, a in ages)        # never beyond t0 + horizon
    assert min(late) >= 0.1                                     # really late, and still used
    assert sum(m.fallback for m in phase2) / len(phase2) < 0.05
    # plans older than their horizon on arrival are never used: fallback from then on
    assert all(m.fallback for _, m in phase3[i_fb:]) and phase3[-1][0] > w_exp
    assert d_ms_end["bad_dropped"] == c_sp_end["corrupted_sent"] > 0
    assert c_sp_end["corrupted"] - c_sp_end["corrupted_sent"] <= 1 + c_sp_end["queued"]


@pytest.mark.timeout(90)
def test_lockstep_missing_plan_times_out_with_a_clear_error(procs, base_port, tmp_path):
    P = base_port
    lock = ("--set", "lockstep.timeout_s=2")
    planner = service(procs, "planner", P, tmp_path, *lock, mode="lockstep")
    interp = service(procs, "interpolator", P, tmp_path, *lock, "--remap", f"plan={FAULT_NS}/plan",
                     mode="lockstep")
    msim = service(procs, "motor_sim", P, tmp_path, *lock, mode="lockstep")
    # plans 0 .. 99 (t0 = 0 .. 0.99 s) pass, every later one is lost
    sh = shim(procs, P, tmp_path, "shim_drop", "plan", "--skip", "100", "--drop", "1", mode="lockstep")
    tap = Tap(P, connect=(sh.endpoint,), shim_out=f"{FAULT_NS}/plan")
    try:
        assert_alive(tap, tmp_path, {"planner", "interpolator", "motor_sim"}, 30)
        wait(lambda: (tap.diag("shim_drop") or {}).get("matched"), 20, "shim connected")
        time.sleep(0.5)
        tap.start(duration_s=30.0)
        rc_i = interp.wait(30)
        w_i = time.monotonic()
        rc_m = msim.wait(30)
        w_m = time.monotonic()
        planner_alive = planner.poll() is None
    finally:
        tap.close()
    passed = {m.seq for _, m in tap.since("shim_out")}
    assert passed == set(range(100))
    t0_drop = first(tap.since("plan"), lambda x: x[1].seq == 100)[1].t_ns
    assert t0_drop == 1_000_000_000
    w_last_sp = tap.since("setpoint")[-1][0]
    log_i, log_m = interp.log.read_text(), msim.log.read_text()
    figure("lockstep_timeout", dropped_plan_t0_s=t0_drop * 1e-9,
           interpolator_exit_after_last_setpoint_s=w_i - w_last_sp,
           motor_sim_exit_after_interpolator_s=w_m - w_i, interpolator_rc=rc_i, motor_sim_rc=rc_m)
    assert rc_i == 1 and rc_m == 1
    assert f"interpolator: no plan for t0 = {t0_drop * 1e-9:.3f} s within 2.0 s" in log_i, log_i[-2000:]
    assert "motor_sim: no setpoint for t = " in log_m and "within 2.0 s" in log_m, log_m[-2000:]
    assert 1.5 < w_i - w_last_sp < 6.0            # the timeout, not a hang
    assert planner_alive


# ----------------------------------------------------------------------------- overload
def _plan_until(procs, base_port: int, logdir: Path, sets: tuple[str, ...], n_plans: int):
    """planner, interpolator and motor_sim (realtime, ``sets`` for each) started, the clock started,
    run until the Tap has ``n_plans`` plans; (planner process, the closed Tap with what it kept, a
    planner diag from after that, motor_sim's latest diag)."""
    planner = service(procs, "planner", base_port, logdir, *sets)
    service(procs, "interpolator", base_port, logdir, *sets)
    service(procs, "motor_sim", base_port, logdir, *sets, "--wait-start")
    tap = Tap(base_port)
    try:
        assert_alive(tap, logdir, {"planner", "interpolator", "motor_sim"}, 60)
        tap.start()
        wait(lambda: len(tap.since("plan")) >= n_plans, 60, f"{n_plans} NMPC plans")
        after = time.monotonic()
        d_pl = wait(lambda: tap.diag("planner", after), 5, "a planner diag")
        d_ms = tap.diag("motor_sim")
    finally:
        tap.close()
    return planner, tap, d_pl, d_ms


@pytest.mark.timeout(120)
def test_slow_ticks_make_the_live_planner_plan_with_the_coarse_nmpc(procs, base_port, tmp_path):
    """The planner process with a slow threshold every real tick exceeds (planner.coarse.slow_tick
    0.01 of its period, a window of 3 ticks): its first plans have the fine NMPC's 33 knots, then
    every plan the coarse one's 17 (no tick is fast enough to go back), its diag says so, its log
    names the switch, and the plant stays up."""
    P = base_port
    sets = ("--set", "planner.mode=nmpc", "--set", "planner.coarse.slow_tick=0.01",
            "--set", "planner.coarse.fast_tick=0.005", "--set", "planner.coarse.window=3")
    planner, tap, d_pl, d_ms = _plan_until(procs, P, tmp_path, sets, 30)
    fell = bool(d_ms.get("fell"))
    plans = sorted((m.seq, len(m.knots_s)) for _, m in tap.since("plan"))
    figure("coarse_switch", plans=len(plans), fine_plans=sum(k == 33 for _, k in plans),
           coarse_plans=sum(k == 17 for _, k in plans), coarse=d_pl["coarse"], switches=d_pl["coarse_switches"])
    # seq 0-2 fine (the third fills the window), every later one coarse
    assert all(k == (33 if seq < 3 else 17) for seq, k in plans), plans[:8]
    assert d_pl["coarse"] == 1 and d_pl["coarse_switches"] == 1 and d_pl["coarse_plans"] == d_pl["plans"] - 3
    assert not fell
    log = planner.log.read_text()
    assert "coarse NMPC N=16 (dt 0.050 s) for slow ticks" in log and "to the coarse NMPC (N 16, dt 50 ms)" in log


@pytest.mark.timeout(120)
def test_slow_planner_degrades_rate_and_delay_compensation_stays_exact(procs, base_port, tmp_path):
    """NMPC with 400 ADMM iterations per tick (~10x its 100 Hz budget): the planner overruns, runs
    at a lower rate, and every setpoint is its plan evaluated at its own t - t_start (without the
    stance hold, which blends in plans older than hold_after_s: tests/test_hold.py)."""
    P = base_port
    # the fine NMPC throughout: the coarse one (planner.coarse) would take over and halve the tick
    slow = ("--set", "planner.mode=nmpc", "--set", "planner.nmpc.admm_iters=400",
            "--set", "interpolator.hold=false", "--set", "planner.coarse.dt_s=0")
    _, tap, d_pl, d_ms = _plan_until(procs, P, tmp_path, slow, 25)
    plans = {m.seq: m for _, m in tap.since("plan")}
    t0s = np.array(sorted(p.t_ns for p in plans.values())[1:]) * 1e-9    # the first tick is longer
    starts = sorted(p.t_start_ns for p in plans.values())
    checked, moved, err, ages = 0, 0, 0.0, []
    for _, sp in tap.since("setpoint"):
        p = plans.get(sp.plan_seq)
        if sp.fallback or p is None:
            continue
        # every tick of the window (Setpoint.ahead) while p is the newest plan started: p at t - t_start
        nxt = next((t for t in starts if t > p.t_start_ns), None)
        for j in range(sp.ticks):
            t = sp.t_ns + j * sp.step_ns
            if nxt is not None and t >= nxt:       # a newer plan may have taken over inside the window
                break
            q_des, qd_des, tau_ff = sp.at(t)
            s = (t - p.t_start_ns) * 1e-9
            q, qd, tau = evaluate(p, s)
            err = max(err, np.abs(q - q_des).max(), np.abs(qd - qd_des).max(), np.abs(tau - tau_ff).max())
            q0, _, tau0 = evaluate(p, 0.0)
            moved += bool(np.abs(q0 - q_des).max() > 1e-6 or np.abs(tau0 - tau_ff).max() > 1e-6)
            ages.append(s)
            checked += 1
    rate_sim = (len(t0s) - 1) / (t0s[-1] - t0s[0])
    figure("planner_overload", plan_rate_sim_hz=rate_sim, planner_rate_wall_hz=d_pl["rate_hz"],
           configured_hz=CFG.planner.rate_hz, overruns=d_pl["overruns"], plans=d_pl["plans"],
           plan_total_ms=d_pl["total_ms"], setpoints_checked=checked,
           setpoints_differing_from_knot0=moved, max_abs_error=err,
           median_eval_age_s=float(np.median(ages)), max_eval_age_s=max(ages),
           motor_sim_rtf=d_ms["realtime_factor"])
    assert d_pl["overruns"] >= 10 and rate_sim < 0.5 * CFG.planner.rate_hz
    assert checked > 500 and err < 1e-12
    assert moved > 0.5 * checked               # the check discriminates: plans vary over time
    assert max(ages) <= HORIZON_S


@pytest.mark.timeout(120)
def test_recorder_falling_behind_drops_its_own_data_not_the_control_loop(stacks):
    figures = {}
    # a queue of one: the writer sleeps 10 ms whenever the queue is empty (services/recorder/node.py),
    # and every 10 ms a state, a setpoint window and about one plan arrive, so the writer falls behind
    # at any speed of the host (with 10 it kept up once the windows came every 10 ticks)
    for name, sets in (("baseline", ("recorder.level=full",)),
                       ("small_queue", ("recorder.level=full", "recorder.queue_size=1"))):
        port = free_base_port()
        stack = stacks(name, port, wait_start=True, sets=sets)
        tap = Tap(port)
        try:
            up_and_start(stack, tap, 0.2)
            w0 = time.monotonic()
            time.sleep(5.0)
            d_ms = fresh(tap, "motor_sim")
            d_rec = fresh(tap, "recorder")
            seqs = [m.seq for w, m in tap.since("state", w0)]
        finally:
            tap.close()
            stack.down()
        ticks = d_ms["sim_time_s"] * 1000
        figures[name] = {"rtf": d_ms["realtime_factor"], "setpoints_per_tick": d_ms["setpoints_used"] / ticks,
                         "dropped_queue": d_rec["dropped_queue"], "received": d_rec["received"],
                         "overruns_per_tick": d_ms["overruns"] / ticks,
                         "state_seq_gaps": int(np.sum(np.diff(seqs) != 1)),
                         "ms_bad_dropped": d_ms["bad_dropped"], "ms_setpoints_old": d_ms["setpoints_old"]}
        assert len(rrc.RrdReader(stack.rrd).store()) > 0
    b, s = figures["baseline"], figures["small_queue"]
    figure("recorder_overload", **{f"{k}_{n}": v for n, f in figures.items() for k, v in f.items()})
    assert b["dropped_queue"] == 0 and s["dropped_queue"] > 0
    for f in (b, s):                             # nothing lost on the control path
        assert f["state_seq_gaps"] == 0 and f["ms_bad_dropped"] == 0 and f["ms_setpoints_old"] == 0
    # same pace (the two runs are sequential: on a shared 2-core machine their real-time factors
    # differ by up to ~20 % from run to run whatever the recorder does)
    assert s["rtf"] >= 0.6 * b["rtf"]
    assert s["setpoints_per_tick"] >= 0.7 * b["setpoints_per_tick"]


@pytest.mark.timeout(90)
def test_the_real_time_factor_of_a_finished_run_stays_that_of_the_run(stacks, base_port):
    """A realtime run of a set duration: once motor_sim is done, the real-time factor its diag keeps
    answering with is that of the run (simulated over wall time while the clock ran), the same in
    every later diag, not one that decays with the wall time since the end."""
    stack = stacks("rtf", base_port, wait_start=True)
    tap = Tap(base_port)
    try:
        d1 = run_timed(stack, tap, 1.0)
        time.sleep(1.5)
        d2 = fresh(tap, "motor_sim")
    finally:
        tap.close()
    assert d1["sim_time_s"] == d2["sim_time_s"] == pytest.approx(1.0)
    assert d2["done"] and d2["realtime_factor"] == d1["realtime_factor"] > 0.0


@pytest.mark.timeout(150)
def test_motor_sim_steps_a_window_period_per_wakeup_and_one_tick_unbatched(stacks):
    """realtime, motor_sim.realtime_batch (the default): one wake-up of motor_sim's loop per window
    period (10 ticks); unbatched: one wake-up per tick. Either way a state once per window, every
    tick stepped, and the windows' setpoints taken."""
    every = CFG.interpolator.window_every_ticks
    seen = {}
    for batched in (True, False):
        port = free_base_port()
        stack = stacks(f"batch_{batched}", port, wait_start=True,
                       sets=(f"motor_sim.realtime_batch={str(batched).lower()}",))
        tap = Tap(port)
        try:
            w0 = time.monotonic()
            d = run_timed(stack, tap, 1.0)
            times = sorted({m.t_ns for _, m in tap.since("state", w0)})
        finally:
            tap.close()
            stack.down()
        seen[batched] = d
        ticks = d["ticks"]
        assert ticks == 1000 and not d["fell"]
        assert d["ticks_per_wakeup"] == (every if batched else 1)
        # the last batch's wait is not made (the run ends at its last tick)
        assert ticks // d["ticks_per_wakeup"] - 1 <= d["wakeups"] <= ticks // d["ticks_per_wakeup"]
        assert set(np.diff(times)) == {every * 1_000_000}      # a state every window period
        # the windows were taken (most of them and most ticks with their own setpoint, also when a
        # loaded machine makes some late)
        got = {k: d[k] for k in ("setpoints_used", "ticks_new_setpoint", "fallback_ticks", "setpoints_late")}
        assert d["setpoints_used"] >= 0.5 * ticks / every and d["ticks_new_setpoint"] >= 0.5 * ticks, got
    assert seen[True]["wakeups"] * every <= seen[False]["wakeups"] + every


# ----------------------------------------------------------------------------- shutdown
@pytest.mark.timeout(90)
def test_sigterm_to_the_stack_flushes_every_recording_and_log(stacks, base_port):
    stack = stacks("shutdown", base_port, wait_start=True)
    tap = Tap(base_port)
    try:
        up_and_start(stack, tap, 2.0)
    finally:
        tap.close()
    w0 = time.monotonic()
    stack.down()
    down_s = time.monotonic() - w0
    assert stack.status() == {}
    logs = {s: service_log(stack, s) for s in SERVICES}
    for s in SERVICES:
        assert "signal 15: stopping" in logs[s], (s, logs[s][-1500:])
    m = re.search(r"motor_sim stopped at t = ([0-9.]+) s", logs["motor_sim"])
    assert m, logs["motor_sim"][-3000:]
    assert "planner stopped at t = " in logs["planner"], logs["planner"][-3000:]      # stacks, if stuck
    assert "interpolator stopped at t = " in logs["interpolator"], logs["interpolator"][-3000:]
    r = re.search(r"closed after draining in ([0-9.]+) s \(complete\): (\{.*\})", logs["recorder"])
    assert r, logs["recorder"][-1500:]
    counters = ast.literal_eval(r.group(2))
    t_end = float(m.group(1))        # the clock after its last tick: a state at every multiple of
    every = state_every_ticks(CFG)   # `every` ticks up to t_end (a batch's last state goes out before its sleep)
    n_states = int(round(t_end * 1000)) // every + 1
    store = rrc.RrdReader(stack.rrd).store()                    # needs the footer
    ents = read_rrd(stack.rrd)
    t_last = ents["/state/base_height"][-1][0]
    figure("clean_shutdown", down_wall_s=down_s, recorder_drain_s=float(r.group(1)),
           states_published=n_states, states_logged=counters["logged_state"],
           dropped_queue=counters["dropped_queue"], rrd_bytes=stack.rrd.stat().st_size,
           rrd_chunks=len(store), last_recorded_t_s=t_last * 1e-9)
    assert counters["dropped_queue"] == 0 and counters["write_errors"] == 0
    assert counters["received_state"] == n_states                # every state reached it; logged: the
    kept_every = max(1, round(CFG.recorder.light.state_every / every))    # kept ones and the last one
    last_skipped = (n_states - 1) % kept_every != 0
    assert counters["logged_state"] == counters["kept_state"] + last_skipped
    assert abs(t_last * 1e-9 - (n_states - 1) * every * 0.001) < 1e-6
