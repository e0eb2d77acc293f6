"""Access: the default sessions stay on loopback without scouting; access control (transport.acl)
lets only the commander publish cmd/* and only the planner plan; TLS between hosts
(deploy/zenoh/tls.json5).

Every process is started through the ``procs`` fixture (stopped by PID), every wait is bounded, and
nothing is sent to an address outside 127.0.0.0/8.
"""
from __future__ import annotations

import dataclasses
import ipaddress
import json
import os
import re
import shutil
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from shared.config import REPO_ROOT, load_stack_config
from shared.errors import ConfigError
from shared.messages import Diag
from shared.topics import SERVICES
from shared.transport import (Node, config_facts, read_credentials, session_facts,
                              write_credentials, zenoh_config)
from services.commander.profiles import make_velocity
from wbmpc.stack import Stack

pytestmark = pytest.mark.slow

CFG = load_stack_config()
STACK = ("planner", "interpolator", "motor_sim", "recorder")
SCOUT_PORT = 7446               # Zenoh multicast scouting (224.0.0.224:7446)


# --------------------------------------------------------------------------- helpers
def _common_argv(base_port: int, sets: tuple[str, ...]) -> list[str]:
    """The options of shared/service.py every service is started with."""
    argv = ["--mode", "realtime", "--base-port", str(base_port), "--set", "planner.mode=static"]
    for s in sets:
        argv += ["--set", s]
    return argv


def _argv(svc: str, base_port: int, tmp: Path, sets: tuple[str, ...]) -> list[str]:
    return _common_argv(base_port, sets) + (["--rrd", str(tmp / "x.rrd")] if svc == "recorder" else [])


def _start_stack(procs, base_port: int, tmp: Path, sets: tuple[str, ...] = ()) -> dict:
    out = {}
    for svc in STACK:
        log = open(tmp / f"{svc}.log", "wb")
        out[svc] = procs.start([sys.executable, "-m", f"services.{svc}",
                                *_argv(svc, base_port, tmp, sets)],
                               cwd=REPO_ROOT, stdout=log, stderr=subprocess.STDOUT)
        log.close()
    return out


def _logs(tmp: Path) -> str:
    return "\n".join(f"--- {p.name}\n{p.read_text(errors='replace')[-1500:]}"
                     for p in sorted(tmp.glob("*.log")))


def _transport(base_port: int, **over):
    return dataclasses.replace(CFG.transport, base_port=base_port, **over)


def _latest_diags(box, services, timeout: float, pred=lambda d: True) -> dict:
    """service -> newest Diag satisfying ``pred`` once every service in ``services`` has one."""
    got: dict = {}
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and not set(services) <= set(got):
        d = box.get(timeout=0.1)
        if d is not None and d.service in services and pred(d):
            got[d.service] = d
    for d in box.drain():
        if d.service in services and pred(d):
            got[d.service] = d
    return got


def _hex_ip(h: str) -> str:
    raw = bytes.fromhex(h)
    if len(raw) == 4:
        return str(ipaddress.IPv4Address(raw[::-1]))
    return str(ipaddress.IPv6Address(b"".join(raw[i:i + 4][::-1] for i in range(0, 16, 4))))


def _sockets(pid: int) -> list[tuple]:
    """(proto, local ip, local port, remote ip, remote port, tcp state) of every inet socket of pid."""
    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            m = re.fullmatch(r"socket:\[(\d+)\]", os.readlink(f"/proc/{pid}/fd/{fd}"))
        except OSError:
            continue
        if m:
            inodes.add(m.group(1))
    out = []
    for proto in ("tcp", "tcp6", "udp", "udp6"):
        with open(f"/proc/{pid}/net/{proto}") as f:
            next(f)
            for line in f:
                cols = line.split()
                if cols[9] in inodes:
                    (lip, lport), (rip, rport) = (c.split(":") for c in cols[1:3])
                    out.append((proto, _hex_ip(lip), int(lport, 16), _hex_ip(rip), int(rport, 16),
                                cols[3]))
    return out


def _loopback(ip: str) -> bool:
    return ipaddress.ip_address(ip).is_loopback


def _velocity(seq: int) -> bytes:
    return make_velocity(CFG.commands, 0.1, 0.0, 0.0, None, t_apply_ns=0, seq=seq,
                         t_ns=time.time_ns()).encode()


# --------------------------------------------------------------------------- 1. default config
@pytest.mark.timeout(90)
def test_default_sessions_listen_on_loopback_only_without_scouting(procs, base_port, tmp_path):
    ps = _start_stack(procs, base_port, tmp_path)
    cfg = _transport(base_port)
    tool = Node(cfg, None)
    try:
        missing = tool.wait_alive(set(STACK), timeout=40)
        assert not missing, f"not alive: {missing}\n{_logs(tmp_path)}"
        diags = tool.inbox(tool.topics.diag_all, Diag.decode)
        latest = _latest_diags(diags, STACK, timeout=10)
        assert set(latest) == set(STACK), _logs(tmp_path)

        # the Zenoh settings of each running service, as it reports them in its diag
        for i, svc in enumerate(STACK):
            facts = latest[svc].values
            assert facts["zenoh_mode"] == "peer", (svc, facts)
            assert facts["zenoh_listen"] == f"tcp/127.0.0.1:{base_port + i}", (svc, facts)
            connect = facts["zenoh_connect"].split()
            assert connect and all(re.fullmatch(r"tcp/127\.0\.0\.1:\d+", e) for e in connect), facts
            assert facts["zenoh_multicast_scouting"] is False, (svc, facts)
            assert facts["zenoh_gossip_scouting"] is False, (svc, facts)
            assert facts["zenoh_acl"] is False, (svc, facts)

        # what the tool session is linked to: the four services, on 127.0.0.1, on their ports
        links = tool.session.info.links()
        hosts = {h for link in links for h in (link.src, link.dst)}
        assert all(re.fullmatch(r"tcp/127\.0\.0\.1:\d+", h) for h in hosts), hosts
        assert {int(link.dst.rsplit(":", 1)[1]) for link in links} == \
            {base_port + i for i in range(len(STACK))}
        peers = {str(z) for z in tool.session.info.peers_zid()}
        assert len(peers) == len(STACK), peers
        assert peers == {latest[s].values["zenoh_zid"] for s in STACK}

        # the OS view: each PID listens on exactly its 127.0.0.1 port, no IPv6, no UDP (no scouting)
        for i, svc in enumerate(STACK):
            socks = _sockets(ps[svc].pid)
            listening = [(s[1], s[2]) for s in socks if s[0].startswith("tcp") and s[5] == "0A"]
            assert listening == [("127.0.0.1", base_port + i)], (svc, socks)
            assert not [s for s in socks if s[0].endswith("6")], (svc, socks)
            udp = [s for s in socks if s[0].startswith("udp")]
            assert not udp, (svc, udp)
            assert not [s for s in socks if SCOUT_PORT in (s[2], s[4])], (svc, socks)
            established = [s for s in socks if s[0] == "tcp" and s[5] == "01"]
            assert established and all(_loopback(s[1]) and _loopback(s[3]) for s in established)
        if shutil.which("ss"):          # the same with ss: nothing of theirs on 0.0.0.0 or ::
            out = subprocess.run(["ss", "-H", "-lntup"], capture_output=True, text=True,
                                 timeout=10).stdout
            for svc in STACK:
                mine = [ln.split() for ln in out.splitlines() if f"pid={ps[svc].pid}," in ln]
                assert [c[4] for c in mine] == [f"127.0.0.1:{base_port + STACK.index(svc)}"], mine
    finally:
        tool.close()


# --------------------------------------------------------------------------- 2. access control
def test_acl_config_needs_credentials_and_never_publishes_passwords(tmp_path):
    cfg = _transport(7447, acl=True)
    with pytest.raises(ConfigError, match="transport.credentials"):
        zenoh_config(cfg, "planner")
    (tmp_path / "partial.txt").write_text("planner:secret\n")
    with pytest.raises(ConfigError, match="'commander'"):
        zenoh_config(dataclasses.replace(cfg, credentials=str(tmp_path / "partial.txt")), "commander")
    (tmp_path / "bad.txt").write_text("planner secret\n")
    with pytest.raises(ConfigError, match="bad.txt:1"):
        read_credentials(tmp_path / "bad.txt")

    creds = write_credentials(tmp_path / "users.txt")
    assert stat.S_IMODE(creds.stat().st_mode) == 0o600
    users = read_credentials(creds)
    assert set(users) == {*SERVICES, "tool"} and len(set(users.values())) == len(users)
    assert read_credentials(write_credentials(tmp_path / "u2.txt")) != users   # fresh per run
    cfg = dataclasses.replace(cfg, credentials=str(creds))
    for svc in (*SERVICES, None):
        facts = config_facts(zenoh_config(cfg, svc))
        assert facts["zenoh_user"] == (svc or "tool")
        assert facts["zenoh_acl"] is (svc in STACK)       # enforced where sessions are accepted
        assert not any(p in json.dumps(facts) for p in users.values())
    # usrpwd identifies the dialing side only: the planner dials everyone, nobody dials the planner
    for i, svc in enumerate(STACK):
        dialed = config_facts(zenoh_config(cfg, svc))["zenoh_connect"].split()
        assert dialed == [f"tcp/127.0.0.1:{7447 + j}" for j in range(i + 1, len(STACK))], svc

    # wbmpc/stack.py writes the run's credentials into the run folder, only their path in the conf
    st = Stack(tmp_path, sets=("transport.acl=true",))
    assert st.credentials == tmp_path.resolve() / "zenoh-users.txt"
    assert stat.S_IMODE(st.credentials.stat().st_mode) == 0o600
    conf = st.conf.read_text()
    assert f"transport.credentials={st.credentials}" in conf
    assert not any(p in conf for p in read_credentials(st.credentials).values())
    off = tmp_path / "off"
    off.mkdir()
    assert Stack(off).credentials is None and not (off / "zenoh-users.txt").exists()


@pytest.mark.timeout(60)
def test_acl_only_the_planner_publishes_plans(base_port, tmp_path):
    creds = write_credentials(tmp_path / "users.txt")
    cfg = _transport(base_port, acl=True, credentials=str(creds))
    nodes = []
    try:
        interp = Node(cfg, "interpolator")      # a listener: enforces acl.json5
        nodes.append(interp)
        t = interp.topics
        got: list[tuple[str, bytes]] = []
        interp.subscribe_raw(t.everything, lambda k, d: got.append((k, d)))
        planner, commander, tool = Node(cfg, "planner"), Node(cfg, "commander"), Node(cfg, None)
        nodes += [planner, commander, tool]
        for n in (planner, commander, tool):
            assert n.wait_matching(t.plan, 10), n.service
        for n in (commander, tool):              # admitted sessions that are not the planner
            n.put_raw(t.plan, f"plan from {n.service}".encode())
            n.session.put(f"{t.ns}/{t.robot}/**", f"wildcard from {n.service}".encode())
            n.session.put(f"{t.ns}/{t.robot}/*", f"wildcard from {n.service}".encode())
        tool.put_raw(t.diag("tool"), b"diag from tool")          # an open topic
        planner.put_raw(t.plan, b"plan from planner")
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and len(got) < 2:
            time.sleep(0.02)
        time.sleep(0.3)                          # anything else in flight arrives meanwhile
        assert sorted(got) == [(t.diag("tool"), b"diag from tool"), (t.plan, b"plan from planner")]

        # what the services publish in their diag (session_facts): flat scalars, no password
        facts = session_facts(interp)
        d = Diag.decode(Diag(seq=0, t_ns=0, service="interpolator", values=facts).encode())
        assert d.values == facts and facts["zenoh_zid"] == str(interp.session.info.zid())
        assert facts["zenoh_acl"] is True and facts["zenoh_user"] == "interpolator"
        assert not any(pw in json.dumps(facts) for pw in read_credentials(creds).values())
    finally:
        for n in reversed(nodes):
            n.close()


@pytest.mark.timeout(90)
def test_acl_only_the_commander_reaches_the_planner(procs, base_port, tmp_path):
    creds = write_credentials(tmp_path / "zenoh-users.txt")
    ps = _start_stack(procs, base_port, tmp_path,
                      ("transport.acl=true", f"transport.credentials={creds}"))
    cfg = _transport(base_port, acl=True, credentials=str(creds))
    nodes = []
    try:
        tool = Node(cfg, None)                   # user "tool": admitted, may read and watch
        nodes.append(tool)
        t = tool.topics
        missing = tool.wait_alive(set(STACK), timeout=40)
        assert not missing, f"not alive under ACL: {missing}\n{_logs(tmp_path)}"
        diags = tool.inbox(t.diag_all, Diag.decode)
        first = _latest_diags(diags, ("planner",), timeout=10).get("planner")
        assert first is not None, f"no planner diag under ACL\n{_logs(tmp_path)}"
        base = first.values["cmd_received"]

        # rogues: no credentials, a wrong password, and admitted users that are not the commander
        anon = Node(_transport(base_port), None)
        (tmp_path / "wrong.txt").write_text("commander:not-the-password\n")
        forged = Node(_transport(base_port, acl=True, credentials=str(tmp_path / "wrong.txt")),
                      "commander")
        zc = zenoh_config(cfg, None)             # a tool session with the interpolator's identity
        zc.insert_json5("transport/auth/usrpwd", json.dumps(
            {"user": "interpolator", "password": read_credentials(creds)["interpolator"]}))
        impostor = zenoh.open(zc)
        nodes += [anon, forged]
        try:
            assert tool.wait_matching(t.cmd_velocity, 5)        # admitted: sees the subscriber
            time.sleep(1.5)                                     # as long for the refused ones
            for n in (anon, forged):                            # refused at the handshake
                assert not n.publisher(t.cmd_velocity).matching_status.matching, n.service
                assert not list(n.session.info.peers_zid()), n.service
            for i in range(5):
                for n in (anon, forged, tool):
                    n.put_raw(t.cmd_velocity, _velocity(i))
                impostor.put(t.cmd_velocity, _velocity(i))
            for key in (f"{t.ns}/{t.robot}/cmd/*", f"{t.ns}/{t.robot}/**"):
                tool.session.put(key, _velocity(99))
                impostor.put(key, _velocity(99))
        finally:
            impostor.close()
        diags.drain()                           # planner diags from before the rogue publications
        time.sleep(0.6)                         # three diag periods
        after = _latest_diags(diags, ("planner",), timeout=5).get("planner")
        assert after is not None, _logs(tmp_path)
        assert after.values["cmd_received"] == base, after.values
        assert after.values["bad_dropped"] == 0, after.values

        # the commander: delivered
        commander = Node(cfg, "commander")
        nodes.append(commander)
        assert commander.wait_matching(t.cmd_velocity, 10)
        for i in range(3):
            commander.put_raw(t.cmd_velocity, _velocity(i))
        got = _latest_diags(diags, ("planner",), timeout=5,
                            pred=lambda d: d.values["cmd_received"] >= base + 3)
        assert got and got["planner"].values["cmd_received"] == base + 3, _logs(tmp_path)

        # and the stack still runs under ACL: the planner's plans reach the interpolator
        run = _latest_diags(diags, ("interpolator",), timeout=5,
                            pred=lambda d: d.values["plans_received"] > 0)
        assert run, f"no plan reached the interpolator under ACL\n{_logs(tmp_path)}"
        assert all(p.poll() is None for p in ps.values()), _logs(tmp_path)
    finally:
        for n in reversed(nodes):
            n.close()


# --------------------------------------------------------------------------- 3. TLS
def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, timeout=30)


def _pki(d: Path) -> None:
    """CA "wbmpc-ca" with leaves "planner" and "commander" (SAN 127.0.0.1); "rogue" from "evil-ca"."""
    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    for ca in ("wbmpc-ca", "evil-ca"):
        _openssl("req", "-x509", *ec, "-keyout", f"{ca}.key", "-out", f"{ca}.pem", "-days", "1",
                 "-subj", f"/CN={ca}", "-addext", "basicConstraints=critical,CA:TRUE",
                 "-addext", "keyUsage=critical,keyCertSign,cRLSign", cwd=d)
    (d / "leaf.ext").write_text("subjectAltName=IP:127.0.0.1\nbasicConstraints=CA:FALSE\n"
                                "keyUsage=digitalSignature\nextendedKeyUsage=serverAuth,clientAuth\n")
    for leaf, ca in (("planner", "wbmpc-ca"), ("commander", "wbmpc-ca"), ("rogue", "evil-ca")):
        _openssl("req", *ec, "-keyout", f"{leaf}.key", "-out", f"{leaf}.csr", "-subj", f"/CN={leaf}",
                 cwd=d)
        _openssl("x509", "-req", "-in", f"{leaf}.csr", "-CA", f"{ca}.pem", "-CAkey", f"{ca}.key",
                 "-CAcreateserial", "-out", f"{leaf}.pem", "-days", "1", "-extfile", "leaf.ext", cwd=d)


def _tls_config(listen: list[str], connect: list[str], tls: dict) -> zenoh.Config:
    """deploy/zenoh/tls.json5 with the test's endpoints and certificate paths."""
    zc = zenoh.Config.from_file(str(REPO_ROOT / "deploy" / "zenoh" / "tls.json5"))
    zc.insert_json5("listen/endpoints", json.dumps(listen))
    zc.insert_json5("connect/endpoints", json.dumps(connect))
    for k in ("root_ca_certificate", "listen_private_key", "listen_certificate",
              "connect_private_key", "connect_certificate"):
        zc.insert_json5(f"transport/link/tls/{k}", json.dumps(tls.get(k)))
    return zc


@pytest.mark.timeout(60)
@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl")
def test_tls_delivers_with_the_ca_and_refuses_sessions_without_it(base_port, tmp_path):
    tpl = zenoh.Config.from_file(str(REPO_ROOT / "deploy" / "zenoh" / "tls.json5"))
    assert all(e.startswith("tls/") for k in ("listen", "connect")
               for e in json.loads(tpl.get_json(f"{k}/endpoints")))
    assert json.loads(tpl.get_json("transport/link/tls/enable_mtls")) is True
    assert json.loads(tpl.get_json("scouting/multicast/enabled")) is False
    assert json.loads(tpl.get_json("scouting/gossip/enabled")) is False

    _pki(tmp_path)
    k = {n: str(tmp_path / n) for n in os.listdir(tmp_path)}
    ep = f"tls/127.0.0.1:{base_port}"

    def leaf(name, ca="wbmpc-ca.pem"):
        return {"root_ca_certificate": k[ca], "connect_private_key": k[f"{name}.key"],
                "connect_certificate": k[f"{name}.pem"]}

    server = zenoh.open(_tls_config([ep], [], {**leaf("planner"),
                                               "listen_private_key": k["planner.key"],
                                               "listen_certificate": k["planner.pem"]}))
    sessions = [server]
    try:
        got: list[bytes] = []
        server.declare_subscriber("wbmpc/humanoid/cmd/velocity",
                                  lambda s: got.append(s.payload.to_bytes()))
        clients = {
            "commander": _tls_config([], [ep], leaf("commander")),
            "no CA": _tls_config([], [ep], {"connect_private_key": k["commander.key"],
                                            "connect_certificate": k["commander.pem"]}),
            "no certificate": _tls_config([], [ep], {"root_ca_certificate": k["wbmpc-ca.pem"]}),
            "foreign certificate": _tls_config([], [ep], leaf("rogue")),
            "foreign CA": _tls_config([], [ep], leaf("commander", ca="evil-ca.pem")),
        }
        plain = zenoh.Config.from_file(str(REPO_ROOT / "deploy" / "zenoh" / "loopback.json5"))
        plain.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{base_port}"]))
        opened = {name: zenoh.open(zc) for name, zc in clients.items()}
        opened["plain tcp"] = zenoh.open(plain)
        sessions += opened.values()
        heard = {name: [] for name in opened}
        for name, s in opened.items():
            s.declare_subscriber("wbmpc/humanoid/plan", lambda x, name=name: heard[name].append(1))
        pubs = {name: s.declare_publisher("wbmpc/humanoid/cmd/velocity") for name, s in opened.items()}
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and not pubs["commander"].matching_status.matching:
            time.sleep(0.02)
        time.sleep(1.0)                  # the refused sessions had the same time to connect
        for name, pub in pubs.items():
            pub.put(name.encode())
        for _ in range(3):
            server.put("wbmpc/humanoid/plan", b"plan")
        deadline = time.monotonic() + 3
        while time.monotonic() < deadline and not got:
            time.sleep(0.02)
        time.sleep(0.3)

        assert got == [b"commander"]
        assert len(heard["commander"]) == 3
        links = opened["commander"].info.links()
        assert [(l.dst) for l in links] == [ep] and links[0].src.startswith("tls/127.0.0.1:")
        for name in opened:
            if name != "commander":
                assert not list(opened[name].info.peers_zid()), name
                assert not heard[name], name
    finally:
        for s in reversed(sessions):
            s.close()
