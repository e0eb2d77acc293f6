"""The live stack as a user sees it: ``wbmpc status`` and ``wbmpc reset``.

Figures come from the services' diag (published every ``*.diag_period_s``, 0.2 s by default),
read by a tool Zenoh session for a short bounded time, next to each process's supervisor state.
"""
from __future__ import annotations

import json
import sys
import time

from shared.config import StackConfig
from shared.errors import WbmpcError
from shared.messages import Control, Diag
from shared.transport import Node

DIAG_SERVICES = ("planner", "interpolator", "motor_sim", "recorder")


class DiagReader:
    """A tool session subscribed to every service's diag."""

    def __init__(self, cfg: StackConfig):
        self.cfg = cfg
        self.node = Node(cfg.transport, None)
        self.box = self.node.inbox(self.node.topics.diag_all, Diag.decode, maxlen=512)

    def sample(self, timeout_s: float = 3.0, services=DIAG_SERVICES) -> dict[str, Diag]:
        """The newest diag of every service that published one within ``timeout_s`` (returns as
        soon as each of ``services`` has; the diag of a tool session is ignored)."""
        got: dict[str, Diag] = {}
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0 and not all(s in got for s in services):
            d = self.box.get(timeout=min(left, 0.1))
            if d is not None and d.service in DIAG_SERVICES:
                got[d.service] = d
        for d in self.box.drain():                     # anything newer that came meanwhile
            if d.service in DIAG_SERVICES:
                got[d.service] = d
        return got

    def peers(self) -> int:
        return len(list(self.node.session.info.peers_zid()))

    def close(self) -> None:
        self.node.close()

    def __enter__(self) -> "DiagReader":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _num(v, default=None):
    return v if isinstance(v, (int, float)) and not isinstance(v, bool) else default


def report(services: dict[str, str], diags: dict[str, Diag], run_dir=None, settings=None) -> dict:
    """The status as a JSON-ready dict (keys in the README), from supervisor states and diags."""
    ms = diags["motor_sim"].values if "motor_sim" in diags else {}
    pl = diags["planner"].values if "planner" in diags else {}
    it = diags["interpolator"].values if "interpolator" in diags else {}
    fell_at = _num(ms.get("fell_at_s"))
    return {
        "run_dir": str(run_dir) if run_dir else None,
        "base_port": (settings or {}).get("base_port"), "acl": (settings or {}).get("acl"),
        "services": dict(services),
        "diag_from": sorted(diags),
        "sim_time_s": _num(ms.get("sim_time_s")),
        "run_sim_time_s": _num(ms.get("run_sim_time_s")),
        "episode": _num(ms.get("episode")),
        "realtime_factor": _num(ms.get("realtime_factor")),
        "fell": ms.get("fell") if "fell" in ms else None,
        "fell_at_s": fell_at if fell_at is not None and fell_at >= 0 else None,
        "falls": _num(ms.get("falls")),
        "torso_height_m": _num(ms.get("torso_height_m")),
        "base_velocity": {k: _num(ms.get(f"base_{k}")) for k in ("vx", "vy", "wz")},
        "command": {k: _num(pl.get(f"cmd_{k}")) for k in ("vx", "vy", "wz", "height")},
        "planner": {"rate_hz": _num(pl.get("rate_hz")), "tick_ms": _num(pl.get("total_ms")),
                    "mode": pl.get("mode"), "plans": _num(pl.get("plans")),
                    "episode_plans": _num(pl.get("episode_plans")),
                    "overruns": _num(pl.get("overruns")), "cmd_received": _num(pl.get("cmd_received")),
                    "push_steps": _num(pl.get("push_steps")),
                    "coarse": bool(pl["coarse"]) if _num(pl.get("coarse")) is not None else None,
                    "coarse_plans": _num(pl.get("coarse_plans")),
                    "coarse_switches": _num(pl.get("coarse_switches"))},
        "interpolator": {"fallback": it.get("fallback") if "fallback" in it else None,
                         "fallback_ticks": _num(it.get("fallback_ticks")),
                         "episode_fallback_ticks": _num(it.get("episode_fallback_ticks"))},
        "cpu_cores": {s: _num(diags[s].values.get("cpu_cores")) if s in diags else None
                      for s in DIAG_SERVICES},
    }


def _f(v, fmt: str, unit: str = "") -> str:
    return "-" if v is None else f"{v:{fmt}}{unit}"


def _yes(v) -> str:
    return "-" if v is None else ("yes" if v else "no")


def format_report(r: dict) -> str:
    """The plain-text status."""
    head = f"stack in {r['run_dir']}" if r["run_dir"] else "stack"
    if r.get("base_port") is not None:
        head += f"  (base port {r['base_port']}, ACL {'on' if r.get('acl') else 'off'})"
    lines = [head, "  service        state      cpu cores"]
    for name in DIAG_SERVICES:
        state = r["services"].get(name, "-")
        lines.append(f"  {name:13s}  {state:9s}  {_f(r['cpu_cores'].get(name), '.2f')}")
    fell = _yes(r["fell"])
    if r["fell"]:
        fell += f" (at t = {_f(r['fell_at_s'], '.3f', ' s')})"
    bv, c, p, i = r["base_velocity"], r["command"], r["planner"], r["interpolator"]
    lines += [
        f"  sim time       {_f(r['sim_time_s'], '.3f', ' s')} (episode {_f(r['episode'], 'd')}, "
        f"run {_f(r['run_sim_time_s'], '.1f', ' s')})   real-time factor {_f(r['realtime_factor'], '.2f')}",
        f"  torso height   {_f(r['torso_height_m'], '.3f', ' m')}   fell: {fell}   "
        f"falls this run: {_f(r['falls'], 'd')}",
        f"  base velocity  vx {_f(bv['vx'], '+.3f')}  vy {_f(bv['vy'], '+.3f')} m/s  "
        f"wz {_f(bv['wz'], '+.3f')} rad/s",
        f"  command        vx {_f(c['vx'], '+.3f')}  vy {_f(c['vy'], '+.3f')} m/s  "
        f"wz {_f(c['wz'], '+.3f')} rad/s  height {_f(c['height'], '.3f', ' m')}",
        f"  planner        {_f(p['rate_hz'], '.1f', ' Hz')}, tick {_f(p['tick_ms'], '.1f', ' ms')} "
        f"({p['mode'] or '-'}; plans {_f(p['plans'], 'd')}, this episode {_f(p['episode_plans'], 'd')}, "
        f"overruns {_f(p['overruns'], 'd')}, commands received {_f(p['cmd_received'], 'd')}, "
        f"push steps {_f(p['push_steps'], 'd')})"
        + ("" if p.get("coarse") is None else
           f"; NMPC {'coarse (slow ticks)' if p['coarse'] else 'fine'}, coarse plans {_f(p['coarse_plans'], 'd')}, "
           f"switches {_f(p['coarse_switches'], 'd')}"),
        f"  interpolator   fallback: {_yes(i['fallback'])} (fallback ticks {_f(i['fallback_ticks'], 'd')}, "
        f"this episode {_f(i['episode_fallback_ticks'], 'd')})",
    ]
    missing = [s for s in DIAG_SERVICES if s not in r["diag_from"]]
    if missing:
        lines.append(f"  no diag from: {', '.join(missing)}")
    return "\n".join(lines)


def no_diag_reason(cfg: StackConfig, peers: int) -> str:
    t = cfg.transport
    if peers == 0 and t.acl:
        return (f"not authorised: the stack on {t.host}:{t.base_port}.. refused this session "
                f"(transport.acl is on; credentials {t.credentials or 'not given'})")
    if peers == 0:
        return f"no service of the stack on {t.host}:{t.base_port}.. is reachable"
    return "the services publish no diag (still starting?)"


def send_reset(reader: DiagReader, timeout_s: float = 20.0) -> tuple[Diag, Diag]:
    """Publish a "reset" control message and wait until motor_sim reports the next episode:
    (motor_sim's diag before, the first one of the new episode). The message carries the
    simulated time it was sent at (the recording marks it there)."""
    before = reader.sample(timeout_s=3.0, services=("motor_sim",)).get("motor_sim")
    if before is None:
        raise WbmpcError(f"no diag from motor_sim within 3 s: {no_diag_reason(reader.cfg, reader.peers())}")
    node, key = reader.node, reader.node.topics.control
    if not node.wait_matching(key, 5.0):
        raise WbmpcError(f"no subscriber on {key}: motor_sim is not subscribed (is it running?)")
    episode = before.values.get("episode", 1)
    node.put(key, Control(seq=node.next_seq(key), t_ns=before.t_ns, action="reset", duration_s=0.0))
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        d = reader.box.get(timeout=0.2)
        if d is not None and d.service == "motor_sim" and d.values.get("episode", 1) > episode:
            return before, d
    raise WbmpcError(f"motor_sim did not start a new episode within {timeout_s:g} s "
                     f"(see its log for 'reset')")


def print_json(r: dict, stream=sys.stdout, indent: int | None = 2) -> None:
    stream.write(json.dumps(r, indent=indent) + "\n")
    stream.flush()
