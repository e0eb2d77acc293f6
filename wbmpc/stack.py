"""The supervised stack: every service under supervisord, logs and recording in a run folder."""
from __future__ import annotations

import os
import shlex
import signal
import string
import subprocess
import sys
import tempfile
import time
from datetime import datetime
from pathlib import Path

from shared.config import REPO_ROOT, load_stack_config
from shared.errors import WbmpcError
from shared.livestack import runs_dir

TEMPLATE = REPO_ROOT / "deploy" / "supervisord.conf.in"
RUNS = runs_dir()          #: the runs folder (<repo>/runs; $WBMPC_RUNS overrides it)
SERVICES = ("recorder", "planner", "interpolator", "motor_sim")


def new_run_dir(prefix: str) -> Path:
    runs = runs_dir()
    d = runs / f"{datetime.now().strftime('%Y%m%d-%H%M%S')}-{prefix}"
    i = 1
    while d.exists():
        d = runs / f"{datetime.now().strftime('%Y%m%d-%H%M%S')}-{prefix}-{i}"
        i += 1
    (d / "logs").mkdir(parents=True)
    return d


class Stack:
    """supervisord running planner, interpolator, motor_sim and recorder for one run folder."""

    def __init__(self, run_dir: Path, *, config: str | None = None, mode: str | None = None,
                 seed: int | None = None, base_port: int | None = None, rrd: Path | None = None,
                 wait_start: bool = False, sets: tuple[str, ...] = (), connect: str | None = None):
        self.run_dir = Path(run_dir).resolve()
        self.conf = self.run_dir / "supervisord.conf"
        common = []
        if config:
            common += ["--config", str(Path(config).resolve())]
        if mode:
            common += ["--mode", mode]
        if seed is not None:
            common += ["--seed", str(seed)]
        if base_port is not None:
            common += ["--base-port", str(base_port)]
        for assignment in sets:
            common += ["--set", assignment]
        self.credentials = None          # per-run Zenoh credentials (transport.acl), see shared/transport.py
        transport = load_stack_config(config, sets=tuple(sets)).transport
        if transport.acl and not transport.credentials:
            from shared.transport import write_credentials
            self.credentials = write_credentials(self.run_dir / "zenoh-users.txt")
            common += ["--set", f"transport.credentials={self.credentials}"]
        self.rrd = Path(rrd).resolve() if rrd else self.run_dir / "recording.rrd"
        sock = self.run_dir / "supervisor.sock"
        if len(str(sock)) > 100:        # AF_UNIX path limit
            sock = Path(tempfile.mkdtemp(prefix="wbmpc-")) / "supervisor.sock"
        self.socket = sock
        text = string.Template(TEMPLATE.read_text()).substitute(
            run_dir=str(self.run_dir), repo=str(REPO_ROOT), python=shlex.quote(sys.executable),
            socket=str(sock), common=" ".join(shlex.quote(c) for c in common),
            recorder_args=(f"--connect {shlex.quote(connect)}" if connect   # a live viewer, no file
                           else f"--rrd {shlex.quote(str(self.rrd))}"),
            motor_sim_args="--wait-start" if wait_start else "")
        self.conf.write_text(text)

    @classmethod
    def attach(cls, run_dir: Path) -> "Stack | None":
        """The stack whose supervisord runs for ``run_dir`` (None if it is not running)."""
        st = cls.__new__(cls)
        st.run_dir = Path(run_dir).resolve()
        st.conf = st.run_dir / "supervisord.conf"
        st.rrd = st.run_dir / "recording.rrd"
        pid = st.supervisord_pid() if st.conf.exists() else None
        return st if pid is not None and _alive(pid) else None

    # ------------------------------------------------------------------ control
    def _ctl(self, *args: str, timeout: float = 30.0) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "supervisor.supervisorctl", "-c", str(self.conf),
                               *args], capture_output=True, text=True, timeout=timeout)

    def supervisord_pid(self) -> int | None:
        try:
            return int((self.run_dir / "supervisord.pid").read_text().strip())
        except (OSError, ValueError):
            return None

    def up(self, timeout: float = 30.0) -> None:
        r = subprocess.run([sys.executable, "-m", "supervisor.supervisord", "-c", str(self.conf)],
                           capture_output=True, text=True, timeout=timeout, cwd=REPO_ROOT)
        if r.returncode != 0:
            raise WbmpcError(f"supervisord failed to start: {r.stderr.strip() or r.stdout.strip()}")
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            st = self.status()
            if st and all(st.get(s) in ("RUNNING",) for s in SERVICES):
                return
            if st and any(v in ("FATAL", "BACKOFF") for v in st.values()):
                break
            time.sleep(0.2)
        raise WbmpcError(f"services did not all start: {self.status()}; logs in {self.run_dir / 'logs'}")

    def status(self) -> dict[str, str]:
        """service -> supervisor state (RUNNING, STARTING, EXITED, ...); {} if not running."""
        try:
            r = self._ctl("status", timeout=10)
        except subprocess.TimeoutExpired:
            return {}
        out = {}
        for line in r.stdout.splitlines():
            parts = line.split()
            if len(parts) >= 2 and parts[0] in SERVICES:
                out[parts[0]] = parts[1]
        return out

    def pid(self, service: str, attempts: int = 3, timeout: float = 20.0) -> int:
        """The service's process id, from supervisorctl (retried: on a loaded machine one call has
        taken more than 10 s; WbmpcError after ``attempts`` x ``timeout`` s)."""
        for _ in range(attempts):
            try:
                r = self._ctl("pid", service, timeout=timeout)
                break
            except subprocess.TimeoutExpired:
                continue
        else:
            raise WbmpcError(f"supervisorctl did not answer 'pid {service}' in {attempts} tries of "
                             f"{timeout:.0f} s; logs in {self.run_dir / 'logs'}")
        v = r.stdout.strip()
        if not v.isdigit() or int(v) == 0:
            raise WbmpcError(f"{service} is not running: {v}")
        return int(v)

    def down(self, timeout: float = 60.0) -> None:
        """Stop every service (SIGTERM: recordings and logs flushed), then supervisord."""
        pid = self.supervisord_pid()
        if pid is None:
            return
        try:
            self._ctl("shutdown", timeout=timeout)
        except subprocess.TimeoutExpired:
            pass
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and _alive(pid):
            time.sleep(0.1)
        if _alive(pid):
            os.kill(pid, signal.SIGTERM)
            time.sleep(2)
        if _alive(pid):
            os.kill(pid, signal.SIGKILL)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    # a zombie child of ours counts as gone
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False
