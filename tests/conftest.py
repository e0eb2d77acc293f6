"""Shared fixtures: free loopback ports for Zenoh, stacks stopped by PID on teardown."""
import os
import random
import signal
import socket
import subprocess
import time

import pytest

N_PORTS = 5


def _free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def free_base_port() -> int:
    """A base port with N_PORTS consecutive free ports on 127.0.0.1."""
    rng = random.Random(os.getpid() ^ time.monotonic_ns())
    for _ in range(200):
        base = rng.randrange(20000, 40000)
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
