"""`wbmpc bench soak`: the supervised stack in real time for a long while, sampled every 10 s.

The stack (planner, interpolator, motor_sim, recorder under supervisord, as `wbmpc up` starts it)
runs in realtime while a script drives it through the commander API in a loop (walk, stop, turn,
stop, push; or ``--loop stand``: stand and push). Every ``--period`` seconds it samples, for each
service: resident memory (``VmRSS`` of ``/proc/PID/status``), CPU cores used since the last sample
(``utime + stime`` of ``/proc/PID/stat`` per wall second), the pid (a new pid = a restart by the
supervisor), the loop figures of its diag (planner plans, interpolator ticks, motor_sim simulated
time and overruns, recorder messages); and the recording's size on disk (every segment) and
whether the robot is up (the newest state). A robot found down is put back standing (a "reset"
control message, as `wbmpc reset`; ``--no-reset-on-fall``: left lying) so that the hour keeps
walking; each fall is counted with its time. Rates are per second of the run's simulated time
(motor_sim's ``run_sim_time_s``, which a reset does not set back).

It reports each service's memory slope (least squares over the samples after the warm-up, MB per
hour), the recording rate (bytes written per second of stack time, i.e. simulated time), falls,
overrun bursts (a sample interval in which a loop overran more than ``BURST_FRACTION`` of its
ticks) and restarts. ``--json`` writes the figures and every sample; ``--png`` (default next to the
JSON, else in the run folder) draws the sampled curves when matplotlib is installed
(``pip install -e '.[plot]'``).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import threading
import time
from pathlib import Path

from shared.config import load_stack_config
from shared.errors import WbmpcError
from shared.messages import Control, Diag, State, decode
from wbmpc.stack import SERVICES, Stack, new_run_dir

BURST_FRACTION = 0.1      #: an interval whose overruns exceed this fraction of its ticks is a burst
FALL_HEIGHT_M = 0.35      #: the robot counts as down below this torso height [m] (also if `fell`)

#: (duration [s], action) of one walk loop; actions: ("vel", vx, vy, wz) or ("push", body, fy)
WALK_LOOP = ((15.0, ("vel", 0.3, 0.0, 0.0)), (5.0, ("vel", 0.0, 0.0, 0.0)),
             (10.0, ("vel", 0.0, 0.0, 0.5)), (5.0, ("vel", 0.0, 0.0, 0.0)),
             (0.0, ("push", "base", 20.0)), (10.0, ("vel", 0.0, 0.0, 0.0)),
             (10.0, ("vel", 0.2, 0.0, -0.3)), (5.0, ("vel", 0.0, 0.0, 0.0)))
STAND_LOOP = ((20.0, ("vel", 0.0, 0.0, 0.0)), (0.0, ("push", "base", 20.0)),
              (10.0, ("vel", 0.0, 0.0, 0.0)))


# --------------------------------------------------------------------------- /proc
def rss_mb(pid: int) -> float | None:
    """Resident set size of ``pid`` [MB] (None if it is gone)."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def cpu_s(pid: int) -> float | None:
    """User + system CPU time of ``pid`` (all its threads) [s] (None if it is gone)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


# --------------------------------------------------------------------------- figures (pure)
def slope_per_h(t_s: list[float], y: list[float]) -> float:
    """Least-squares slope of ``y`` against ``t_s`` [unit per hour] (0 with fewer than 2 points)."""
    pts = [(t, v) for t, v in zip(t_s, y) if v is not None]
    if len(pts) < 2:
        return 0.0
    n = len(pts)
    mt = sum(t for t, _ in pts) / n
    my = sum(v for _, v in pts) / n
    stt = sum((t - mt) ** 2 for t, _ in pts)
    if stt <= 0:
        return 0.0
    return sum((t - mt) * (v - my) for t, v in pts) / stt * 3600.0


def overrun_bursts(samples: list[dict], nominal_hz: dict[str, float],
                   fraction: float = BURST_FRACTION) -> list[dict]:
    """Sample intervals in which a service's ``overruns`` counter grew by more than ``fraction``
    of the ticks it should have made (``nominal_hz`` x interval)."""
    out = []
    for a, b in zip(samples, samples[1:]):
        dt = b["t_s"] - a["t_s"]
        for svc, hz in nominal_hz.items():
            oa = a["services"].get(svc, {}).get("overruns")
            ob = b["services"].get(svc, {}).get("overruns")
            if oa is None or ob is None or ob < oa or dt <= 0:
                continue                                  # no figure, or the counter restarted
            frac = (ob - oa) / (hz * dt)
            if frac > fraction:
                out.append({"t_s": b["t_s"], "service": svc, "overruns": ob - oa,
                            "fraction": round(frac, 3)})
    return out


def summarize(samples: list[dict], warmup_s: float, nominal_hz: dict[str, float]) -> dict:
    """The soak's figures from its samples (see the module docstring)."""
    if not samples:
        raise WbmpcError("no samples: the soak ended before its first sample")
    steady = [s for s in samples if s["t_s"] >= warmup_s] or samples
    t = [s["t_s"] for s in steady]
    out: dict = {"duration_s": samples[-1]["t_s"], "samples": len(samples), "warmup_s": warmup_s}
    out["rss_slope_mb_per_h"] = {svc: round(slope_per_h(t, [s["services"].get(svc, {}).get("rss_mb")
                                                            for s in steady]), 2) for svc in SERVICES}
    out["rss_mb"] = {}
    out["cpu_cores_median"] = {}
    for svc in SERVICES:
        rss = [s["services"][svc]["rss_mb"] for s in samples
               if s["services"].get(svc, {}).get("rss_mb") is not None]
        cpu = sorted(s["services"][svc]["cpu_cores"] for s in steady
                     if s["services"].get(svc, {}).get("cpu_cores") is not None)
        out["rss_mb"][svc] = ({"first": round(rss[0], 1), "last": round(rss[-1], 1),
                               "max": round(max(rss), 1)} if rss else None)
        out["cpu_cores_median"][svc] = round(cpu[len(cpu) // 2], 3) if cpu else None
    # recording: bytes on disk + bytes of deleted segments, per second of simulated (stack) time
    a, b = steady[0], steady[-1]
    key = "run_sim_t_s" if a.get("run_sim_t_s") is not None and b.get("run_sim_t_s") is not None else "sim_t_s"
    sim = (b[key] or 0.0) - (a[key] or 0.0)
    wall = b["t_s"] - a["t_s"]
    dbytes = b["recording_bytes"] - a["recording_bytes"]
    out["recording_mb_per_s"] = round(dbytes / 1e6 / sim, 4) if sim > 0 else None
    out["recording_mb_per_wall_s"] = round(dbytes / 1e6 / wall, 4) if wall > 0 else None
    out["recording_mb_on_disk"] = round(b["recording_disk_bytes"] / 1e6, 2)
    out["recording_segments"] = b["recording_files"]
    out["realtime_factor"] = round(sim / wall, 3) if wall > 0 and sim > 0 else None
    pids = {svc: [p for s in samples if (p := s["services"].get(svc, {}).get("pid"))] for svc in SERVICES}
    out["restarts"] = {svc: sum(1 for p, q in zip(v, v[1:]) if p != q) for svc, v in pids.items()}
    downs = [s for s in samples if s["up"] is False]
    out["fell"] = bool(downs)
    out["fell_at_s"] = downs[0]["t_s"] if downs else None
    falls = [q for p, q in zip([{"up": None}] + samples, samples) if p["up"] is not False and q["up"] is False]
    out["falls"] = len(falls)
    out["fall_times_s"] = [q["t_s"] for q in falls]     #: wall time of the sample that saw each fall
    out["overrun_bursts"] = overrun_bursts(samples, nominal_hz)
    return out


# --------------------------------------------------------------------------- the run
class _Watch:
    """Newest state and newest diag of every service, from a tool session (decoded on demand)."""

    def __init__(self, node):
        self._lock = threading.Lock()
        self._state: bytes | None = None
        self.diag: dict[str, dict] = {}
        t = node.topics
        node.subscribe_raw(t.state, self._on_state)
        node.subscribe_raw(t.diag_all, self._on_diag)

    def _on_state(self, _key: str, data: bytes) -> None:
        self._state = data                  # decoded only when sampled

    def _on_diag(self, _key: str, data: bytes) -> None:
        try:
            d = decode(data)
        except WbmpcError:
            return
        if isinstance(d, Diag):
            with self._lock:
                self.diag[d.service] = d.values

    def state(self) -> State | None:
        data = self._state
        if data is None:
            return None
        try:
            return State.decode(data)
        except WbmpcError:
            return None


def _script(cmd, loop, stop: threading.Event, log: list) -> None:
    """Drive the robot through ``loop`` until ``stop``; every command sent is appended to ``log``."""
    t0 = time.monotonic()
    while not stop.is_set():
        for dur, action in loop:
            if stop.is_set():
                return
            try:
                if action[0] == "vel":
                    cmd.velocity(*action[1:])
                else:
                    cmd.push(action[1], (0.0, action[2], 0.0), duration=0.1)
                log.append((round(time.monotonic() - t0, 2), action))
            except WbmpcError as e:         # no subscriber (a service restarting): try the next one
                log.append((round(time.monotonic() - t0, 2), ("error", str(e))))
            if stop.wait(dur):
                return


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False


def _pids(stack: Stack, known: dict[str, int]) -> dict[str, int]:
    """service -> pid of the running process: the known pids that are still alive; the others
    from `supervisorctl status` (a new pid is a restart by the supervisor)."""
    out = {s: p for s, p in known.items() if _alive(p)}
    if len(out) == len(SERVICES):
        return out
    for _ in range(3):                    # supervisorctl can time out on a loaded machine
        try:
            r = stack._ctl("status", timeout=20)
        except Exception:  # timed out: try again
            continue
        for line in r.stdout.splitlines():
            parts = line.replace(",", " ").split()
            if len(parts) >= 4 and parts[0] in SERVICES and parts[1] == "RUNNING" and parts[2] == "pid":
                out[parts[0]] = int(parts[3])
        break
    return out


def _recording(stack: Stack, diag: dict) -> tuple[int, int, int]:
    """(bytes written in total, bytes on disk, files) of the recording's segments."""
    rrd = stack.rrd
    files = sorted(rrd.parent.glob(f"{rrd.stem}*{rrd.suffix}"))
    disk = sum(f.stat().st_size for f in files if f.exists())
    deleted = int(diag.get("rrd_bytes_deleted", 0) or 0)
    return disk + deleted, disk, len(files)


LOOP_FIGURES = {"planner": ("plans", "overruns"), "interpolator": ("ticks", "overruns"),
                "motor_sim": ("sim_time_s", "overruns", "realtime_factor"),
                "recorder": ("received", "dropped_queue", "logged", "queue_len", "queue_mb")}


def run_soak(duration_s: float, period_s: float = 10.0, loop: str = "walk", base_port: int | None = None,
             config: str | None = None, sets: tuple[str, ...] = (), say=print,
             reset_on_fall: bool = True) -> tuple[dict, Path]:
    """Start the stack, drive it, sample it every ``period_s`` for ``duration_s``; stop it.
    Returns (figures, run folder)."""
    from services.commander.api import Commander
    from shared.transport import Node

    cfg = load_stack_config(config, sets=sets)
    port = base_port if base_port is not None else cfg.transport.base_port
    run_dir = new_run_dir("soak")
    stack = Stack(run_dir, config=config, mode="realtime", seed=cfg.seed, base_port=port, sets=sets)
    say(f"bench soak: {duration_s:.0f} s, {loop} loop, sampled every {period_s:.0f} s; stack in {run_dir}")
    stack.up()
    node = cmd = None
    stop = threading.Event()
    sent: list = []
    samples: list[dict] = []
    script = None
    try:
        node = Node(dataclasses.replace(cfg.transport, base_port=port), None)
        watch = _Watch(node)
        missing = node.wait_alive(set(SERVICES), timeout=60)
        if missing:
            raise WbmpcError(f"services not reachable: {sorted(missing)}; logs in {run_dir / 'logs'}")
        cmd = Commander(config, base_port=port, connect_timeout=10.0)
        script = threading.Thread(target=_script, args=(cmd, WALK_LOOP if loop == "walk" else STAND_LOOP,
                                                        stop, sent), name="soak-script", daemon=True)
        t0 = time.monotonic()
        last_cpu: dict[str, tuple[int, float, float]] = {}
        script.start()
        k = 0
        pids: dict[str, int] = {}
        while True:
            now = time.monotonic() - t0
            pids = _pids(stack, pids)
            sample = {"t_s": round(now, 2), "services": {}}
            for svc in SERVICES:
                pid = pids.get(svc)
                row: dict = {"pid": pid}
                if pid is not None:
                    row["rss_mb"] = rss_mb(pid)
                    c = cpu_s(pid)
                    prev = last_cpu.get(svc)
                    if c is not None and prev is not None and prev[0] == pid and now > prev[2]:
                        row["cpu_cores"] = round((c - prev[1]) / (now - prev[2]), 3)
                    if c is not None:
                        last_cpu[svc] = (pid, c, now)
                d = watch.diag.get(svc, {})
                for key in LOOP_FIGURES[svc] + ("cpu_cores",):
                    if key in d and not isinstance(d[key], str):
                        row[key if key != "cpu_cores" else "diag_cpu_cores"] = d[key]
                sample["services"][svc] = row
            st = watch.state()
            sample["sim_t_s"] = st.t_ns * 1e-9 if st is not None else None
            sample["run_sim_t_s"] = watch.diag.get("motor_sim", {}).get("run_sim_time_s")
            sample["up"] = (None if st is None else bool(not st.fell and st.q[2] > FALL_HEIGHT_M))
            if reset_on_fall and sample["up"] is False:
                node.put(node.topics.control, Control(seq=node.next_seq(node.topics.control), t_ns=st.t_ns,
                                                      action="reset", duration_s=0.0))
                sample["reset"] = True
            total, disk, files = _recording(stack, watch.diag.get("recorder", {}))
            sample.update(recording_bytes=total, recording_disk_bytes=disk, recording_files=files)
            samples.append(sample)
            rs = sample["services"]
            say(f"  t {now:7.1f} s  sim {sample['sim_t_s'] or 0:7.1f} s  up {sample['up']}"
                + ("  (reset)" if sample.get("reset") else "") + "  RSS [MB] "
                + " ".join(f"{s} {rs[s].get('rss_mb') or 0:.0f}" for s in SERVICES)
                + f"  rec CPU {rs['recorder'].get('cpu_cores', float('nan')):.2f}"
                + f"  recording {disk / 1e6:.1f} MB in {files}")
            if now >= duration_s - 1e-6:
                break
            k += 1
            wait = t0 + min(k * period_s, duration_s) - time.monotonic()
            if wait > 0:
                time.sleep(wait)
    finally:
        stop.set()
        if script is not None:
            script.join(15)
        if cmd is not None:
            cmd.close()
        if node is not None:
            node.close()
        say("stopping the stack ...")
        stack.down()
    nominal = {"motor_sim": 1.0 / cfg.motor_sim.io_dt, "planner": cfg.planner.rate_hz,
               "interpolator": 1.0 / cfg.motor_sim.io_dt}
    out = summarize(samples, warmup_s=min(60.0, duration_s / 4), nominal_hz=nominal)
    out.update(loop=loop, period_s=period_s, reset_on_fall=reset_on_fall, run_dir=str(run_dir), record=cfg.recorder.level
               if hasattr(cfg.recorder, "level") else None, commands_sent=len(sent),
               command_errors=sum(1 for _, a in sent if a[0] == "error"), sample_rows=samples)
    return out, run_dir


# --------------------------------------------------------------------------- output
def plot(result: dict, path: Path) -> bool:
    """Draw RSS, CPU and the recording size over time to ``path`` (False if matplotlib is missing)."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    rows = result["sample_rows"]
    t = [r["t_s"] / 60 for r in rows]
    fig, ax = plt.subplots(3, 1, figsize=(9, 9), sharex=True)
    for svc in SERVICES:
        ax[0].plot(t, [r["services"][svc].get("rss_mb") for r in rows], label=
                   f"{svc} ({result['rss_slope_mb_per_h'][svc]:+.1f} MB/h)")
        ax[1].plot(t, [r["services"][svc].get("cpu_cores") for r in rows], label=svc)
    ax[0].set_ylabel("RSS [MB]")
    ax[0].legend(fontsize=8)
    ax[1].set_ylabel("CPU [cores]")
    ax[1].legend(fontsize=8)
    ax[2].plot(t, [r["recording_bytes"] / 1e6 for r in rows], label="written")
    ax[2].plot(t, [r["recording_disk_bytes"] / 1e6 for r in rows], label="on disk")
    downs = [r["t_s"] / 60 for r in rows if r["up"] is False]
    if downs:
        ax[2].axvline(downs[0], color="r", ls="--", label="fell")
    ax[2].set_ylabel("recording [MB]")
    ax[2].set_xlabel("wall time [min]")
    ax[2].legend(fontsize=8)
    fig.suptitle(f"wbmpc bench soak: {result['duration_s']:.0f} s, {result['loop']} loop, "
                 f"recording {result['recording_mb_per_s']} MB/s of stack time")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return True


def print_report(r: dict) -> None:
    print(f"soak {r['duration_s']:.0f} s ({r['samples']} samples, slopes after {r['warmup_s']:.0f} s), "
          f"real-time factor {r['realtime_factor']}")
    print(f"{'service':13s} {'RSS first/last/max [MB]':>25s} {'slope [MB/h]':>13s} {'CPU [cores]':>12s} "
          f"{'restarts':>9s}")
    for svc in SERVICES:
        m = r["rss_mb"][svc] or {"first": 0, "last": 0, "max": 0}
        cpu = r["cpu_cores_median"][svc]
        print(f"{svc:13s} {m['first']:8.1f} {m['last']:8.1f} {m['max']:7.1f} "
              f"{r['rss_slope_mb_per_h'][svc]:13.1f} {cpu if cpu is not None else float('nan'):12.3f} "
              f"{r['restarts'][svc]:9d}")
    print(f"recording: {r['recording_mb_per_s']} MB per second of stack time "
          f"({r['recording_mb_per_wall_s']} MB per wall second), {r['recording_mb_on_disk']} MB on disk "
          f"in {r['recording_segments']} file(s)")
    print(f"fell: {r['fell']} ({r['falls']} fall(s), seen at {r.get('fall_times_s')} s of wall time"
          f"{', each reset' if r.get('reset_on_fall') else ''}); "
          f"overrun bursts: {len(r['overrun_bursts'])}; commands sent {r['commands_sent']} "
          f"({r['command_errors']} failed)")


def main_soak(args) -> int:
    if not args.duration > 0 or not args.period > 0:
        print("wbmpc bench soak: --duration and --period must be positive", file=sys.stderr)
        return 2
    sets = tuple(args.set)
    if args.record:
        sets += (f"recorder.level={args.record}",)
    r, run_dir = run_soak(args.duration, args.period, args.loop, args.base_port, args.config, sets,
                          say=lambda m: print(m, file=sys.stderr, flush=True), reset_on_fall=args.reset_on_fall)
    print_report(r)
    json_path = Path(args.json) if args.json and args.json != "-" else run_dir / "soak.json"
    text = json.dumps(r, indent=2, sort_keys=True)
    if args.json == "-":
        print(text)
    json_path.parent.mkdir(parents=True, exist_ok=True)
    json_path.write_text(text + "\n")
    png = Path(args.png) if args.png else json_path.with_suffix(".png")
    if plot(r, png):
        print(f"curves: {png}")
    else:
        print("curves: matplotlib is not installed (pip install -e '.[plot]'); no PNG written")
    print(f"figures: {json_path}")
    return 0


def add_parser(bs) -> None:
    """Add ``soak`` to the ``wbmpc bench`` subparsers."""
    from services.planner.options import add_qp_option
    b = bs.add_parser("soak", help="the supervised stack in real time for a long while: memory, CPU, "
                                   "recording size, falls, restarts")
    b.add_argument("--duration", type=float, default=600.0, help="wall seconds (default 600)")
    b.add_argument("--period", type=float, default=10.0, help="sampling period [s] (default 10)")
    b.add_argument("--loop", choices=("walk", "stand"), default="walk",
                   help="walk: walk-stop-turn-stop-push-walk loop (default); stand: stand and push")
    b.add_argument("--record", choices=("off", "light", "full"), default=None,
                   help="recording level (= --set recorder.level=...)")
    b.add_argument("--reset-on-fall", action=argparse.BooleanOptionalAction, default=True,
                   help="put a fallen robot back standing and go on (default); --no-reset-on-fall: leave it")
    b.add_argument("--base-port", type=int, default=None)
    b.add_argument("--config", default=None)
    add_qp_option(b)
    b.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    b.add_argument("--json", default=None, help="figures and samples as JSON (default runs/<id>/soak.json)")
    b.add_argument("--png", default=None, help="sampled curves (default: the JSON path with .png)")
    b.set_defaults(func=main_soak)
