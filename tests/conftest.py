"""Shared fixtures: free loopback ports for Zenoh, stacks stopped by PID on teardown."""
import inspect
import os
import re
import random
import signal
import socket
import subprocess
import time

import pytest

N_PORTS = 10     #: the five services' listeners (base_port + i) and the viewer's (base_port + 8)

#: a test whose code uses any of these starts processes, a stack or Ray, or listens on ports: it is
#: marked ``alone`` (``make test`` runs those one at a time, after the in-process tests, which run
#: on two workers). "Its code": the test function, the fixtures it uses (their own code), and the
#: functions and classes of its module that it names, transitively.
ALONE_IF = ("free_base_port", "base_port", "procs", "subprocess", "_cli(", "main([")


def _src(obj) -> str:
    try:
        return inspect.getsource(obj)
    except (OSError, TypeError):
        return ""


def _alone_names(module) -> set[str]:
    """Names of the module's functions and classes whose code (or the code of a module function or
    class it names) uses an ALONE_IF string."""
    own = {n: _src(o) for n, o in vars(module).items()
           if (inspect.isfunction(o) or inspect.isclass(o)) and getattr(o, "__module__", None) == module.__name__}
    alone = {n for n, src in own.items() if any(s in src for s in ALONE_IF)}
    grew = True
    while grew:
        grew = False
        for n, src in own.items():
            if n not in alone and any(re.search(rf"\b{re.escape(m)}\b", src) for m in alone):
                alone.add(n)
                grew = True
    return alone


def _is_alone(item, cache: dict) -> bool:
    if item.get_closest_marker("lockstep_stack") is not None:
        return False        # processes, but paced by simulated time: they may share the machine
    if item.get_closest_marker("inprocess_cli") is not None:
        return False        # the CLI called in this process for a command that starts nothing
    module = getattr(item, "module", None)
    if module is None:
        return True
    if module not in cache:
        cache[module] = _alone_names(module)
    names = cache[module]
    texts = [_src(getattr(item, "function", None))]
    for name in item.fixturenames:
        if name in ("base_port", "procs"):
            return True
        for fd in item._fixtureinfo.name2fixturedefs.get(name, ()):
            texts.append(_src(fd.func))
    for text in texts:
        if any(s in text for s in ALONE_IF):
            return True
        if any(re.search(rf"\b{re.escape(m)}\b", text) for m in names):
            return True
    return False


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config, items):
    cache: dict = {}
    for item in items:
        if _is_alone(item, cache):
            item.add_marker(pytest.mark.alone)


def _free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def _ephemeral_low() -> int:
    """The lowest port the kernel hands out for outgoing connections (Linux's default 32768)."""
    try:
        return int(open("/proc/sys/net/ipv4/ip_local_port_range").read().split()[0])
    except (OSError, ValueError, IndexError):
        return 32768


def free_base_port() -> int:
    """A base port with N_PORTS consecutive free ports on 127.0.0.1, below the ephemeral range.

    Inside that range a port can be the local end of another TCP connection on the machine (every
    Zenoh session of a test dials its peers from such ports), and a service cannot listen on it
    while that connection lives ("Address already in use"); the probe here cannot see that in
    advance, since the connection may be made after it.
    """
    rng = random.Random(os.getpid() ^ time.monotonic_ns())
    top = max(min(_ephemeral_low(), 32768) - N_PORTS, 10001)
    for _ in range(200):
        base = rng.randrange(10000, top)
        if all(_free(base + i) for i in range(N_PORTS)):
            return base
    raise RuntimeError("no free port range on 127.0.0.1")


@pytest.fixture
def base_port() -> int:
    return free_base_port()


@pytest.fixture
def procs():
    """Start processes with procs.start(cmd); every one still running is killed by PID at teardown."""
    started: list[subprocess.Popen] = []

    class _P:
        def start(self, cmd, **kw) -> subprocess.Popen:
            p = subprocess.Popen(cmd, **kw)
            started.append(p)
            return p

    yield _P()
    for p in started:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    for p in started:
        try:
            p.wait(timeout=15)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(timeout=5)


@pytest.fixture(scope="session")
def osqp_exact():
    """osqp_exact(P, q, A, l, u, eps) -> x: OSQP run to eps_abs = eps_rel = eps with polishing (a reference
    optimum; fails the test unless OSQP reports solved)."""
    import osqp
    import numpy as np
    import scipy.sparse as sp

    def solve(P, q, A, l, u, eps: float = 1e-10):
        prob = osqp.OSQP()
        prob.setup(P=sp.triu(P, format="csc"), q=q, A=sp.csc_matrix(A), l=l, u=u, eps_abs=eps, eps_rel=eps,
                   max_iter=200000, polishing=True, verbose=False)
        res = prob.solve(raise_error=False)
        assert res.info.status == "solved", res.info.status
        return np.asarray(res.x)
    return solve
