"""Stack traffic captured once, replayed into a real recorder process over Zenoh at real rate.

``capture``: runs a scenario on the supervised stack in lockstep over Zenoh (``wbmpc run``'s own
code) with a tool session subscribed to every key, and stores every sample (key, bytes) with the
simulated time it was seen at (the newest state's) in a pickle file.

``replay``: starts ``python -m services.recorder --rrd PATH --base-port P`` (or uses one already
listening there), publishes the captured samples over loopback paced by their simulated time at
``--rate`` x real time, over and over (each loop moved on in time and sequence numbers, so the
recorder sees one long run, no clock reset), and samples the recorder's RSS, Python-independent
native figures (``/proc/PID/smaps_rollup``) every ``--period`` s. Lockstep setpoints (one per
tick) are sent as the realtime interpolator sends them: windows of ``--window`` ticks
(``Setpoint.ahead``).

    python -m wbmpc.recorder_replay capture --scenario scenarios/walk_mixed.yaml --duration 60 \
        --base-port P --out /tmp/traffic.pkl
    python -m wbmpc.recorder_replay replay --traffic /tmp/traffic.pkl --base-port P \
        --duration 600 --rrd /tmp/r/recording.rrd --json /tmp/r/replay.json
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pickle
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from shared.config import load_stack_config
from shared.messages import Diag, Plan, Push, Setpoint, State, VelocityCommand, decode
from shared.transport import Node, endpoint


# ----------------------------------------------------------------------------- capture
def capture(scenario: str, duration_s: float, base_port: int, out: Path, sets=()) -> int:
    from wbmpc.cli import main as cli_main
    cfg = load_stack_config(None, sets=tuple(sets))
    tcfg = dataclasses.replace(cfg.transport, base_port=base_port)
    samples: list[tuple[int, str, bytes]] = []
    clock = [0]
    lock = threading.Lock()
    stop = threading.Event()

    def on_sample(key: str, data: bytes) -> None:
        with lock:
            if key.endswith("/state"):
                try:
                    clock[0] = decode(data).t_ns
                except Exception:
                    pass
            samples.append((clock[0], key, data))

    def attach() -> None:
        port = base_port        # the planner's listener: up once the stack is
        while not stop.is_set():
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            time.sleep(0.2)
        node = Node(tcfg, None)
        node.subscribe_raw(node.topics.everything, on_sample)
        holder.append(node)

    holder: list = []
    th = threading.Thread(target=attach, daemon=True)
    th.start()
    argv = ["run", scenario, "--mode", "lockstep", "--transport", "zenoh", "--duration", str(duration_s),
            "--base-port", str(base_port), "--json", str(out.with_suffix(".summary.json"))]
    for s in sets:
        argv += ["--set", s]
    rc = cli_main(argv)
    stop.set()
    for n in holder:
        n.close()
    with lock:
        out.write_bytes(pickle.dumps(samples))
    kinds: dict[str, int] = {}
    for _, k, _ in samples:
        kinds[k] = kinds.get(k, 0) + 1
    print(f"captured {len(samples)} samples over {clock[0] * 1e-9:.1f} s of simulated time: {kinds}")
    return rc


# ----------------------------------------------------------------------------- replay
MAX_BEHIND_S = 0.2     #: the replay falls behind its timeline by at most this much (then it slows down)

def _windows(samples, window: int):
    """Lockstep per-tick setpoints grouped into windows of ``window`` ticks (``ahead``)."""
    out, pending = [], []

    def emit():
        head, rest = pending[0][2], [p[2] for p in pending[1:]]
        if rest:
            ahead = np.stack([np.stack([s.q_des, s.qd_des, s.tau_ff]) for s in rest])
            head = dataclasses.replace(head, ahead=ahead, step_ns=rest[0].t_ns - head.t_ns)
        out.append((pending[0][0], pending[0][1], head))
        pending.clear()

    for t, key, msg in samples:
        if isinstance(msg, Setpoint) and window > 1:
            pending.append((t, key, msg))
            if len(pending) == window:
                emit()
        else:
            out.append((t, key, msg))
    if pending:
        emit()
    return out


def _shift(msg, dt_ns: int, dseq: int):
    ch = {"t_ns": msg.t_ns + dt_ns, "seq": msg.seq + dseq}
    if isinstance(msg, (VelocityCommand, Push)):
        ch["t_ns"] = time.time_ns()
        if msg.t_apply_ns:
            ch["t_apply_ns"] = msg.t_apply_ns + dt_ns
    if isinstance(msg, Plan) and msg.t_start_ns >= 0:
        ch["t_start_ns"] = msg.t_start_ns + dt_ns
    if isinstance(msg, Setpoint) and msg.plan_seq >= 0:
        ch["plan_seq"] = msg.plan_seq + dseq
    return dataclasses.replace(msg, **ch)


def _regions(pid: int) -> dict:
    """Resident memory [MB] by kind of mapping (/proc/PID/smaps): glibc's main heap and its thread
    arenas (64 MiB-aligned anonymous heaps), large anonymous reservations (mimalloc's arenas:
    Rerun's Rust heap), 1 MiB anonymous mappings (CPython's object arenas), Zenoh's shared memory,
    thread stacks, files, other anonymous."""
    out: dict[str, float] = {}
    name = kind = None
    size_kb = 0
    with open(f"/proc/{pid}/smaps") as f:
        for line in f:
            head = line.split()
            if "-" in head[0] and not head[0].endswith(":"):
                lo, hi = (int(x, 16) for x in head[0].split("-"))
                name = head[5] if len(head) > 5 else ""
                size_kb = (hi - lo) >> 10
                if name == "[heap]":
                    kind = "glibc_main"
                elif name.startswith("[stack"):
                    kind = "stacks"
                elif "/dev/shm" in name or "zenoh" in name.lower():
                    kind = "shm"
                elif name:
                    kind = "file"
                elif lo % (64 << 20) == 0 and size_kb <= 65536:
                    kind = "glibc_arenas"
                elif size_kb >= (256 << 10):
                    kind = "mimalloc"
                elif size_kb == 1024:
                    kind = "py_arenas"
                elif size_kb in (8192, 8196, 2048, 2052):
                    kind = "stacks"
                else:
                    kind = "anon_other"
            elif head[0] == "Rss:":
                out[kind] = out.get(kind, 0.0) + int(head[1]) / 1024
    return {k: round(v, 2) for k, v in sorted(out.items())}


def _proc_figures(pid: int) -> dict:
    out = {}
    try:
        out["regions"] = _regions(pid)
        for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
            parts = line.split()
            if parts[0] in ("Rss:", "Anonymous:", "Private_Dirty:"):
                out[parts[0].rstrip(":").lower() + "_mb"] = int(parts[1]) / 1024
        out["threads"] = len(os.listdir(f"/proc/{pid}/task"))
        out["maps"] = sum(1 for _ in open(f"/proc/{pid}/maps"))
    except (OSError, IndexError):
        pass
    return out


def replay(traffic: Path, base_port: int, duration_s: float, rrd: Path, rate: float, period_s: float,
           window: int, json_path: Path | None, sets=(), env_extra=None, recorder_pid: int | None = None,
           scenario: str | None = None, wrap: list[str] | None = None) -> dict:
    raw = pickle.loads(traffic.read_bytes())
    msgs = [(t, k, decode(d)) for t, k, d in raw]
    msgs = [m for m in msgs if not isinstance(m[2], type(None))]
    msgs = [m for m in msgs if not (isinstance(m[2], Diag) and m[2].service == "recorder")]  # it sends its own
    msgs = _windows(msgs, window)
    if scenario:                      # the scenario's commands (sent before the capture attached)
        from services.commander.profiles import load_scenario
        from shared.topics import Topics
        c = load_stack_config(None)
        topics = Topics(c.transport.namespace, c.transport.robot)
        t0 = next(t for t, _, m in msgs if isinstance(m, State))
        for t_s, ev in load_scenario(scenario, c.commands, c.motor_sim.push_bodies).events:
            t_ns = int(round(t_s * 1e9))
            ev = dataclasses.replace(ev, t_apply_ns=max(t_ns, 1))
            key = topics.cmd_velocity if isinstance(ev, VelocityCommand) else topics.cmd_push
            msgs.append((max(t0, t_ns), key, ev))
        msgs.sort(key=lambda m: m[0])          # stable: the capture's order within a time
    t_first = next(t for t, _, m in msgs if isinstance(m, State))
    t_last = max(t for t, _, _ in msgs)
    span_ns = t_last - t_first + 1_000_000
    seq_span = max(m.seq for _, _, m in msgs) + 1
    cfg = load_stack_config(None, sets=tuple(sets))
    tcfg = dataclasses.replace(cfg.transport, base_port=base_port)
    proc = None
    if recorder_pid is None:
        rrd.parent.mkdir(parents=True, exist_ok=True)
        cmd = [*(wrap or [sys.executable]), "-m", "services.recorder", "--rrd", str(rrd), "--base-port", str(base_port)]
        for s in sets:
            cmd += ["--set", s]
        env = dict(os.environ, **(env_extra or {}))
        log = open(rrd.with_suffix(".log"), "w")
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)
        recorder_pid = proc.pid
        host, port = endpoint(tcfg, "recorder")[4:].rsplit(":", 1)
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            with socket.socket() as s:
                if s.connect_ex((host, int(port))) == 0:
                    break
            time.sleep(0.2)
    node = Node(tcfg, None)
    pubs_ready = time.monotonic() + 2.0
    while time.monotonic() < pubs_ready:
        time.sleep(0.1)
    rows = []
    wall0 = time.monotonic()
    next_sample = wall0
    loop = 0
    sent = 0
    lag = 0.0
    try:
        while time.monotonic() - wall0 < duration_s:
            dt_ns, dseq = loop * span_ns, loop * seq_span
            loop_wall0 = wall0 + loop * span_ns * 1e-9 / rate
            for t, key, m in msgs:
                due = loop_wall0 + lag + (max(t, t_first) - t_first) * 1e-9 / rate
                now = time.monotonic()
                if now - due > MAX_BEHIND_S:        # starved of CPU: slow down, no burst to catch up
                    lag += now - due
                    due = now
                if due > now:
                    time.sleep(due - now)
                    now = due
                node.put_raw(key, _shift(m, dt_ns, dseq).encode())
                sent += 1
                if now >= next_sample:
                    next_sample += period_s
                    fig = _proc_figures(recorder_pid)
                    row = {"t_s": round(now - wall0, 2), "sim_t_s": round((dt_ns + t) * 1e-9, 2), "sent": sent,
                           "lag_s": round(lag, 2), **fig}
                    rows.append(row)
                    print(json.dumps(row), flush=True)
                if now - wall0 >= duration_s:
                    break
            loop += 1
    finally:
        node.close()
        if proc is not None:
            proc.send_signal(signal.SIGTERM)
            proc.wait(timeout=60)
    ts = [r["t_s"] for r in rows if r["t_s"] >= 60 and "rss_mb" in r]
    rs = [r["rss_mb"] for r in rows if r["t_s"] >= 60 and "rss_mb" in r]
    slope = float(np.polyfit(ts, rs, 1)[0] * 3600) if len(ts) >= 3 else None
    res = {"duration_s": duration_s, "rate": rate, "loops": loop, "sent": sent, "span_s": span_ns * 1e-9,
           "rss_slope_mb_per_h_from_60s": slope, "rows": rows}
    print(f"recorder RSS slope from 60 s: {slope} MB/h over {len(ts)} samples; "
          f"{rows[0].get('rss_mb') if rows else None} -> {rows[-1].get('rss_mb') if rows else None} MB")
    if json_path:
        json_path.write_text(json.dumps(res, indent=1))
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m wbmpc.recorder_replay")
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("capture")
    c.add_argument("--scenario", default="scenarios/walk_mixed.yaml")
    c.add_argument("--duration", type=float, default=60.0)
    c.add_argument("--base-port", type=int, required=True)
    c.add_argument("--out", type=Path, required=True)
    c.add_argument("--set", action="append", default=[])
    r = sub.add_parser("replay")
    r.add_argument("--traffic", type=Path, required=True)
    r.add_argument("--base-port", type=int, required=True)
    r.add_argument("--duration", type=float, default=600.0)
    r.add_argument("--rrd", type=Path, required=True)
    r.add_argument("--rate", type=float, default=1.0)
    r.add_argument("--period", type=float, default=10.0)
    r.add_argument("--window", type=int, default=5)
    r.add_argument("--json", type=Path, default=None)
    r.add_argument("--set", action="append", default=[])
    r.add_argument("--env", action="append", default=[], help="KEY=VALUE for the recorder process")
    r.add_argument("--wrap", default="", help="the recorder's interpreter command, e.g. "
                   "'python -m memray run --native --aggregate -o OUT' (default: this python)")
    r.add_argument("--scenario", default="scenarios/walk_mixed.yaml",
                   help="its commands are replayed too (the capture misses them); '' for none")
    a = ap.parse_args(argv)
    if a.cmd == "capture":
        return capture(a.scenario, a.duration, a.base_port, a.out, a.set)
    env = dict(e.split("=", 1) for e in a.env)
    replay(a.traffic, a.base_port, a.duration, a.rrd, a.rate, a.period, a.window, a.json, a.set, env,
           scenario=a.scenario or None, wrap=a.wrap.split() or None)
    return 0


if __name__ == "__main__":
    sys.exit(main())
