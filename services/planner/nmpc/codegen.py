"""CasADi functions generated as C, compiled once, cached on disk, called through ctypes buffers.

The cache key is a hash of the generated C source (so of the formulation and the model), of the
compiler flags and of the CPU (the code is built with ``-march=native``: a cache copied to another
kind of machine is rebuilt, never run); the library lives in ``$WBMPC_CACHE`` (default
``<repo>/.cache/codegen``). Flags: ``-O3 -march=native`` made the stage Jacobians 1.43x faster here
than ``-O1`` (0.25 against 0.36 ms for N 32; ``-O1 -march=native`` 0.30, ``-O2`` as ``-O3``); the
compile time is dominated by the size of the generated code and the machine's load, not by the
level (here, shared, niced, load average 5-12: N 32 at -O3 -march=native 279 s, -O2 -march=native
about 410 s, -O1 -march=native 398 s; N 16 at -O3 -march=native 265 s, at the former -O1 183 s).
Calls go through preallocated numpy buffers: no CasADi DM conversion on the hot path.
"""
from __future__ import annotations

import ctypes
import hashlib
import logging
import os
import platform
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import casadi as ca
import numpy as np

from shared.config import REPO_ROOT
from shared.errors import WbmpcError

log = logging.getLogger(__name__)
CFLAGS = ("-O3", "-march=native", "-fPIC", "-shared", "-fno-math-errno")


def cpu_tag() -> str:
    """What ``-march=native`` depends on: the CPU model and its feature flags (Linux), else the platform."""
    try:
        info = Path("/proc/cpuinfo").read_text()
    except OSError:
        return platform.machine() + platform.processor()
    keep = [ln for ln in info.splitlines() if ln.startswith(("model name", "flags"))][:2]
    return platform.machine() + "|".join(keep)
_INT = ctypes.c_longlong      # casadi_int in generated code


def cache_dir() -> Path:
    return Path(os.environ.get("WBMPC_CACHE", REPO_ROOT / ".cache" / "codegen"))


#: libraries found or built in this process: (name, cache directory, the functions' ids) ->
#: (the functions, kept alive so that their ids stay theirs; the library's path)
_LOADED: dict[tuple, tuple[tuple[ca.Function, ...], Path]] = {}


def build_library(functions: list[ca.Function], name: str) -> tuple[Path, float]:
    """Generate C for ``functions`` and compile it (cached). Returns (path, compile seconds or 0).

    The same Function objects again in this process (``formulation._symbolic`` shares them) find
    their library without generating the C source for the key (~0.4 s for N 32)."""
    seen = (name, str(cache_dir()), tuple(id(f) for f in functions))
    hit = _LOADED.get(seen)
    if hit is not None and hit[1].exists():
        return hit[1], 0.0
    path, secs = _build_library(functions, name)
    _LOADED[seen] = (tuple(functions), path)
    return path, secs


def _build_library(functions: list[ca.Function], name: str) -> tuple[Path, float]:
    gen = ca.CodeGenerator(f"{name}.c", {"with_header": False, "casadi_int": "long long"})
    for f in functions:
        gen.add(f)
    with tempfile.TemporaryDirectory() as tmp:
        gen.generate(tmp + os.sep)          # a directory prefix: the process's working directory stays
        src = Path(tmp, f"{name}.c").read_text()
    key = hashlib.sha256((src + " ".join(CFLAGS) + ca.__version__ + cpu_tag()).encode()).hexdigest()[:16]
    out = cache_dir() / f"{name}-{key}.so"
    if out.exists():
        return out, 0.0
    out.parent.mkdir(parents=True, exist_ok=True)
    cc = shutil.which(os.environ.get("CC", "gcc")) or shutil.which("cc")
    if cc is None:
        raise WbmpcError("no C compiler found (gcc or cc) to build the NMPC derivatives")
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory(dir=out.parent) as tmp:
        c_path = Path(tmp, f"{name}.c")
        c_path.write_text(src)
        so_tmp = Path(tmp, f"{name}.so")
        log.warning("compiling NMPC derivatives %s (%d kB of C, %s) ...", out.name, len(src) // 1024,
                    " ".join(CFLAGS))
        r = subprocess.run([cc, *CFLAGS, str(c_path), "-o", str(so_tmp), "-lm"],
                           capture_output=True, text=True)
        if r.returncode != 0:
            raise WbmpcError(f"compiling {c_path.name} failed: {r.stderr[-2000:]}")
        os.replace(so_tmp, out)          # atomic: concurrent builders never see a partial file
    dt = time.monotonic() - t0
    log.warning("compiled %s in %.1f s", out.name, dt)
    return out, dt


class Compiled:
    """One generated function called through ctypes with preallocated buffers.

    ``inputs[i]`` and ``outputs[i]`` are numpy arrays holding the nonzeros of each input and output
    (column-major for matrices, as CasADi stores them). Fill the inputs, call, read the outputs.
    :attr:`clock_s` adds up the wall time of every call in this process (the planner reads it
    around a tick: the tick's time in generated code).
    """

    clock_s = 0.0

    def __init__(self, lib: ctypes.CDLL, f: ca.Function):
        self.name = f.name()
        self.f = f
        fn = getattr(lib, self.name)
        fn.restype = ctypes.c_int
        fn.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int]
        self._fn = fn
        work = getattr(lib, f"{self.name}_work")
        sz = [_INT() for _ in range(4)]
        work(*[ctypes.byref(s) for s in sz])
        sz_arg, sz_res, sz_iw, sz_w = (s.value for s in sz)
        self.inputs = [np.zeros(f.nnz_in(i)) for i in range(f.n_in())]
        self.outputs = [np.zeros(f.nnz_out(i)) for i in range(f.n_out())]
        self._arg = (ctypes.c_void_p * max(sz_arg, 1))()
        self._res = (ctypes.c_void_p * max(sz_res, 1))()
        for i, a in enumerate(self.inputs):
            self._arg[i] = a.ctypes.data
        for i, a in enumerate(self.outputs):
            self._res[i] = a.ctypes.data
        self._iw = np.zeros(max(sz_iw, 1), dtype=np.int64)
        self._w = np.zeros(max(sz_w, 1))
        self._iw_p = self._iw.ctypes.data
        self._w_p = self._w.ctypes.data
        incref = getattr(lib, f"{self.name}_incref", None)
        if incref is not None:
            incref()

    def __call__(self) -> None:
        t0 = time.perf_counter()
        rc = self._fn(self._arg, self._res, self._iw_p, self._w_p, 0)
        Compiled.clock_s += time.perf_counter() - t0
        if rc != 0:
            raise WbmpcError(f"generated function {self.name} failed")

    def sparsity_out(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """(rows, cols) of output ``i``'s nonzeros, in storage order."""
        sp = self.f.sparsity_out(i)
        r, c = sp.get_triplet()
        return np.array(r, dtype=np.int64), np.array(c, dtype=np.int64)


def load(functions: list[ca.Function], name: str) -> tuple[dict[str, Compiled], float]:
    """Compile (or reuse) and load ``functions``; returns ({name: Compiled}, compile seconds)."""
    path, secs = build_library(functions, name)
    lib = ctypes.CDLL(str(path))
    return {f.name(): Compiled(lib, f) for f in functions}, secs
