"""The running stack, found instead of re-described: its effective settings in its run folder.

``wbmpc up`` writes ``runs/<id>/stack.json`` (ports, namespace, robot, mode, ACL on/off and the
credentials file, the config file and every ``--set``) and points the symlink ``runs/current`` at
that folder. ``wbmpc cmd``, ``status``, ``reset``, ``down`` and the Python ``Commander`` rebuild
the stack's configuration from it (:func:`live_config`), so no flag given to ``wbmpc up`` needs
repeating. The runs folder is ``<repo>/runs`` (``WBMPC_RUNS`` overrides it, e.g. for tests).

No Zenoh here: :func:`why_unmatched` only reads what a caller's session saw.
"""
from __future__ import annotations

import dataclasses
import json
import os
import socket
from pathlib import Path

from shared.config import REPO_ROOT, StackConfig, load_stack_config
from shared.errors import WbmpcError

STACK_FILE = "stack.json"


class NoStack(WbmpcError):
    """No stack is running (nothing live in runs/current)."""


def runs_dir() -> Path:
    """The folder of the run folders: ``$WBMPC_RUNS`` or ``<repo>/runs``."""
    return Path(os.environ.get("WBMPC_RUNS") or REPO_ROOT / "runs")


def current_link() -> Path:
    return runs_dir() / "current"


def write_stack_file(run_dir: Path, cfg: StackConfig, *, config: str | None, sets: tuple[str, ...],
                     socket_path: Path, recording: Path | str | None) -> Path:
    """Write the effective settings of the run started in ``run_dir`` (``stack.json``)."""
    t = cfg.transport
    data = {"version": 1, "run_dir": str(Path(run_dir).resolve()),
            "config": str(Path(config).resolve()) if config else None, "sets": list(sets),
            "mode": cfg.mode, "seed": cfg.seed, "base_port": t.base_port, "host": t.host,
            "namespace": t.namespace, "robot": t.robot, "acl": bool(t.acl),
            "credentials": t.credentials or None, "supervisor_socket": str(socket_path),
            "recording": str(recording) if recording else None}
    path = Path(run_dir) / STACK_FILE
    path.write_text(json.dumps(data, indent=2) + "\n")
    return path


def read_stack_file(run_dir: Path) -> dict:
    path = Path(run_dir) / STACK_FILE
    try:
        return json.loads(path.read_text())
    except OSError as e:
        raise NoStack(f"{path}: cannot read the stack's settings ({e.strerror})") from None
    except ValueError as e:
        raise WbmpcError(f"{path}: not a stack settings file ({e})") from None


def config_of(settings: dict) -> StackConfig:
    """The stack configuration the run was started with (config file, --set overrides, port)."""
    cfg = load_stack_config(settings.get("config"), sets=tuple(settings.get("sets") or ()))
    tr = dataclasses.replace(cfg.transport, base_port=int(settings["base_port"]))
    if settings.get("credentials"):
        tr = dataclasses.replace(tr, credentials=settings["credentials"])
    return dataclasses.replace(cfg, transport=tr, mode=settings.get("mode", cfg.mode))


def supervisor_alive(settings: dict) -> bool:
    """True if the run's supervisord answers on its socket."""
    path = settings.get("supervisor_socket")
    if not path or not Path(path).exists():
        return False
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(1.0)
        try:
            s.connect(path)
        except OSError:
            return False
    return True


def live_run() -> tuple[Path, dict]:
    """(run folder, settings) of the live stack; :class:`NoStack` if none is running."""
    link = current_link()
    if not link.exists():
        raise NoStack(f"no stack is running (no {link}; start one with `wbmpc up`)")
    run_dir = link.resolve()
    settings = read_stack_file(run_dir)
    if not supervisor_alive(settings):
        raise NoStack(f"no stack is running (the stack of {run_dir} is down; start one with `wbmpc up`)")
    return run_dir, settings


def live_config() -> StackConfig:
    """The configuration of the live stack; :class:`NoStack` if none is running."""
    return config_of(live_run()[1])


def _listening(host: str, port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.settimeout(0.5)
        return s.connect_ex((host, port)) == 0


def why_unmatched(cfg: StackConfig, key: str, what: str, peers: int) -> str:
    """Why a publisher on ``key`` found no subscriber, from the ``peers`` its session has and
    whether the stack's ports are listening."""
    t = cfg.transport
    ports = f"{t.host}:{t.base_port}..{t.base_port + 3}"
    if peers == 0:
        if not any(_listening(t.host, t.base_port + i) for i in range(4)):
            return f"no stack running (nothing listens on {ports})"
        if t.acl:
            return (f"not authorised: the stack on {ports} refused this session (transport.acl is "
                    f"on; credentials {t.credentials or 'not given'})")
        return f"no service of the stack on {ports} accepted this session"
    return f"no subscriber on {key}: {what} is not subscribed (is it running?)"
