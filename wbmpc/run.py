"""`wbmpc run SCENARIO`: a closed-loop run, in process or over Zenoh under the supervisor."""
from __future__ import annotations

import dataclasses
import json
import logging
import sys
import time
from pathlib import Path

from shared.config import StackConfig
from shared.errors import LockstepTimeout, WbmpcError
from shared.messages import Control, Diag, Plan, State
from shared.placement import Placement
from shared.transport import Node
from wbmpc.stack import Stack
from wbmpc.summary import Trace, summarize

log = logging.getLogger(__name__)
NODES = {"planner", "interpolator", "motor_sim", "recorder"}
TRACE_PERIOD_S = 0.005     #: realtime: the trace takes the newest state this often [s]


def _say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def run_zenoh(cfg: StackConfig, events: tuple, duration_s: float, run_dir: Path,
              rrd: Path | None, config_path: str | None, sets: tuple[str, ...] = ()) -> Trace:
    """Start the supervised stack, play the events, run ``duration_s`` of simulated time, stop."""
    stack = Stack(run_dir, config=config_path, mode=cfg.mode, seed=cfg.seed,
                  base_port=cfg.transport.base_port, rrd=rrd, wait_start=True, sets=sets)
    node = None
    _say(f"starting the stack under supervisord ({cfg.mode}); logs in {run_dir / 'logs'}")
    stack.up()
    try:
        tcfg = cfg.transport
        if stack.credentials is not None:          # ACL on: log in with this run's credentials
            tcfg = dataclasses.replace(tcfg, credentials=str(stack.credentials))
        node = Node(tcfg, "commander")             # it sends the scenario's commands
        t = node.topics
        realtime = cfg.mode == "realtime"
        # lockstep: every state (the trace is compared sample for sample); realtime: the newest state
        # every TRACE_PERIOD_S from a ring, so this observer stays light beside the stack it runs
        states = (node.inbox(t.state, State.decode, ring=1) if realtime
                  else node.inbox(t.state, State.decode, maxlen=10_000_000))
        plans = node.inbox(t.plan, Plan.decode, maxlen=1_000_000)
        diags = node.inbox(t.diag_all, Diag.decode, maxlen=100_000)
        missing = node.wait_alive(NODES, timeout=60)
        if missing:
            raise WbmpcError(f"services not reachable over Zenoh: {sorted(missing)}; see {run_dir / 'logs'}")
        for key in (t.cmd_velocity, t.cmd_push, t.control):
            if not node.wait_matching(key, 20):
                raise WbmpcError(f"no subscriber on {key}")
        n_vel = n_push = 0
        for _, ev in events:
            key = t.cmd_velocity if ev.KIND == "cmd_velocity" else t.cmd_push
            node.put(key, dataclasses.replace(ev, seq=node.next_seq(key), t_ns=time.time_ns()))
            n_vel += ev.KIND == "cmd_velocity"
            n_push += ev.KIND == "cmd_push"
        latest: dict[str, dict] = {}

        def pump_diags() -> None:
            for d in diags.drain():
                latest[d.service] = d.values

        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:     # every event must be in hand before t = 0
            pump_diags()
            if (latest.get("planner", {}).get("cmd_received", -1) >= n_vel
                    and latest.get("motor_sim", {}).get("pushes_received", -1) >= 0
                    and latest.get("interpolator") is not None):
                break
            time.sleep(0.05)
        else:
            raise WbmpcError(f"the planner did not confirm the {n_vel} scheduled commands: {latest}")
        # pushes are confirmed by motor_sim only once it steps; they were sent before start, on
        # the same session as the start message, so they arrive first (ordered per session).
        node.put(t.control, Control(seq=0, t_ns=0, action="start", duration_s=duration_s))
        _say(f"running {duration_s:.1f} s of simulated time ...")
        trace = Trace()
        end_ns = int(round(duration_s * 1e9))
        timeout = cfg.lockstep.timeout_s
        last = time.monotonic()
        next_progress = time.monotonic() + 2.0
        if realtime:          # off the planner's solver CPU too (cpus.placement), like the services
            Placement("tool", cfg.mode, cfg.cpus.placement).apply()
        while True:
            if realtime:
                time.sleep(TRACE_PERIOD_S)
                st = states.latest()
                if st is not None and trace.t_ns and st.t_ns <= trace.t_ns[-1]:
                    st = None
            else:
                st = states.get(timeout=0.5)
            pump_diags()
            if st is None:
                if time.monotonic() - last > timeout:
                    raise LockstepTimeout(f"no state for {timeout} s (last t = "
                                          f"{trace.t_ns[-1] * 1e-9 if trace.t_ns else 0:.3f} s); "
                                          f"see {run_dir / 'logs'}")
                continue
            last = time.monotonic()
            trace.add_state(st.t_ns, st.q, st.v, st.fell)
            if time.monotonic() > next_progress:
                next_progress += 2.0
                _say(f"  t = {st.t_ns * 1e-9:6.2f} s  torso {st.q[2]:.3f} m")
            if st.t_ns >= end_ns:
                break
        for p in plans.drain():
            trace.add_plan(p)
        time.sleep(3 * max(cfg.planner.diag_period_s, cfg.motor_sim.diag_period_s))
        pump_diags()
        ms, ip, pl = latest.get("motor_sim", {}), latest.get("interpolator", {}), latest.get("planner", {})
        trace.fallback_ticks = int(ip.get("fallback_ticks", 0))
        trace.hold_ticks = int(ip.get("hold_ticks", 0))
        trace.ticks_covered = int(ip.get("ticks", 0))
        trace.realtime_factor = float(ms.get("realtime_factor", 0.0))
        trace.bad_dropped = int(sum(int(latest.get(s, {}).get("bad_dropped", 0)) for s in latest))
        trace.extra = {"diag": {"planner": pl, "interpolator": ip, "motor_sim": ms,
                                "recorder": latest.get("recorder", {})}}
        return trace
    finally:
        if node is not None:
            node.close()
        _say("stopping the stack ...")
        stack.down()


def recording_writer(cfg: StackConfig, rrd: Path | str | None):
    """The recording writer of an in-process run at the config's recorder level (None: no ``rrd``,
    or the level is off); the caller closes it."""
    if rrd is None or cfg.recorder.level == "off":
        return None
    from services.recorder.writer import RecordingWriter, open_recording
    level = getattr(cfg.recorder, cfg.recorder.level)
    return RecordingWriter(open_recording(rrd=str(rrd), flush_s=level.flush_s), cfg.recorder)


def run_scenario(cfg: StackConfig, events: tuple, duration_s: float, transport: str,
                 run_dir: Path, rrd: Path | None, config_path: str | None,
                 sets: tuple[str, ...] = ()) -> tuple[dict, Trace]:
    """Run closed loop; ``sets`` are the config overrides already applied to ``cfg`` (passed on to
    the service processes in the Zenoh case)."""
    if transport == "inproc":
        # the in-process steps (MuJoCo, the NMPC, SciPy) only when a run needs them: the CLI and the
        # bench commands import this module for its helpers
        from wbmpc.harness import run_inproc
        writer = recording_writer(cfg, rrd)
        try:
            trace = run_inproc(cfg, events, duration_s,
                               on_message=writer.write if writer else None,
                               progress=lambda s: _say(f"  t = {s:6.2f} s"))
        finally:
            if writer is not None:
                writer.close()
    else:
        trace = run_zenoh(cfg, events, duration_s, run_dir, rrd, config_path, sets)
    summary = summarize(trace)
    summary["mode"] = cfg.mode
    summary["transport"] = transport
    summary["seed"] = cfg.seed
    return summary, trace


def write_json(summary: dict, path: str) -> None:
    text = json.dumps(summary, indent=2, sort_keys=True)
    if path == "-":
        print(text)
    else:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(text + "\n")
