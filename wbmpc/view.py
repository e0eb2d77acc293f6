"""``wbmpc view [RUN]`` and ``wbmpc up --viewer``: the Rerun viewer on a recording or a live stack.

Every viewer started here listens on a loopback address only (rerun's own default is every
interface): ``--bind`` is always given and must be a loopback address.
"""
from __future__ import annotations

import ipaddress
import os
import shutil
import subprocess
import sys
from pathlib import Path

from shared.errors import WbmpcError
from shared.livestack import runs_dir


def rerun_exe() -> str:
    """The rerun command of this environment (next to the interpreter, else on PATH)."""
    here = Path(sys.executable).with_name("rerun")
    exe = str(here) if here.exists() else shutil.which("rerun")
    if not exe:
        raise WbmpcError("the rerun viewer is not installed in this environment (pip package rerun-sdk)")
    return exe


def loopback(bind: str) -> str:
    try:
        ok = ipaddress.ip_address(bind).is_loopback
    except ValueError:
        ok = False
    if not ok:
        raise WbmpcError(f"--bind {bind}: the viewer listens on a loopback address only (e.g. 127.0.0.1)")
    return bind


def _segments(folder: Path) -> list[Path]:
    """The recording of a run folder: ``recording.rrd`` and its segments ``recording.NNNN.rrd``
    (the oldest may have been deleted by the cap), in order."""
    return sorted((f for f in folder.glob("recording*.rrd") if f.is_file()),
                  key=lambda f: (f.name != "recording.rrd", f.name))


def find_recording(run: str | None) -> list[Path]:
    """The recording files of ``run`` (an .rrd file, a run folder, or a run id under the runs
    folder); without ``run``, those of the newest recording under the runs folder."""
    if run:
        p = Path(run)
        for cand in (p, runs_dir() / run):
            if cand.is_file():
                return [cand.resolve()]
            if cand.is_dir() and (files := _segments(cand)):
                return [f.resolve() for f in files]
        raise WbmpcError(f"{run}: no such recording (give an .rrd file, a run folder or a run id "
                         f"under {runs_dir()})")
    found = [f for f in runs_dir().glob("*/recording*.rrd") if not f.parent.is_symlink()]
    if not found:
        raise WbmpcError(f"no recording under {runs_dir()} (make one with `wbmpc run` or `wbmpc up`)")
    newest = max(found, key=lambda f: f.stat().st_mtime).parent
    return [f.resolve() for f in _segments(newest)]


def viewer_command(targets, *, web: bool, bind: str = "127.0.0.1", port: int = 9876,
                   web_port: int = 9090) -> list[str]:
    """The rerun command line: ``targets`` (recording files; none: wait for a recorder to connect
    on ``port``), natively or as a web viewer served on ``bind:web_port``."""
    cmd = [rerun_exe(), "--bind", loopback(bind), "--port", str(port)]
    if web:
        cmd += ["--web-viewer", "--web-viewer-port", str(web_port)]
    if isinstance(targets, (str, Path)):
        targets = [targets]
    return cmd + [str(t) for t in targets or ()]


def grpc_url(port: int, bind: str = "127.0.0.1") -> str:
    """Where a recorder streams to a viewer started by :func:`viewer_command` without a target."""
    return f"rerun+http://{bind}:{port}/proxy"


def start_viewer(cmd: list[str], log_path: Path) -> subprocess.Popen:
    """Start a viewer in its own session (it outlives the command; stopped by PID)."""
    log = open(log_path, "ab")
    try:
        return subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                start_new_session=True, env={**os.environ})
    finally:
        log.close()
