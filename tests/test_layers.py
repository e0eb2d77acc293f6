"""The import rules of the architecture, checked on the source with ``ast`` (nothing is imported).

Definitions (every ``.py`` file under ``shared/``, ``services/`` and ``wbmpc/`` is a module):

- **Layers**: ``shared`` (0) <- ``services`` (1) <- ``wbmpc`` (2). A module imports no module of a
  higher layer (tests, examples and ``native/`` are outside the layers).
- **Shells**: ``node.py`` and ``__main__.py`` of every service, and the modules in ``SHELLS``; they
  own the transport, the clock and the process. **Cores**: every other module of ``shared/`` and
  ``services/``, package ``__init__`` files included.
- A core imports no Zenoh and no Rerun, no shell, and neither sleeps nor reads the time of day
  (``time.sleep``, ``time.time``, ``datetime.now``, ... see ``WALL_CLOCK``). Stopwatches that only
  measure durations (``time.perf_counter``, ``time.monotonic``, ``time.process_time``) are allowed:
  cores report their own compute time in plans and diags. Imports inside functions count.
  Transitively: what importing a core loads (its module-level imports, recursively, with every
  parent package) contains no Zenoh, Rerun or shell either.
- A core raises no bare built-in exception (``BARE_EXCEPTIONS``: ``ValueError``, ``KeyError``, ...)
  but a project error (``shared/errors.py``); ``raise NotImplementedError`` without a message (an
  abstract method) is allowed.
- ``services/<a>`` imports nothing of ``services/<b>``.
- The planner reads as its pipeline: ``qp/`` (generic stagewise QP and Riccati-ADMM) imports
  nothing else of the planner; within the planner, a module in ``PLANNER_PIPELINE`` imports only
  modules of a lower rank (model and gait -> formulation -> stagewise map -> QP backends -> solver
  -> core -> node).

Every exception to these rules is listed in ``ALLOWED`` with its reason.
"""
from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
LAYERS = {"shared": 0, "services": 1, "wbmpc": 2}
BANNED_IN_CORES = ("zenoh", "rerun", "rerun_sdk")
WALL_CLOCK = {"time": {"sleep", "time", "time_ns", "localtime", "gmtime", "ctime", "asctime", "strftime"},
              "datetime.datetime": {"now", "utcnow", "today"}, "datetime.date": {"today"},
              "asyncio": {"sleep"}}

SHELLS = {
    "shared.transport": "the one Zenoh adapter (sessions, publishers, subscribers, liveliness)",
    "shared.service": "the common process entry point: arguments, config, logging, signals",
    "shared.ticker": "the one absolute-deadline ticker of the node loops: it sleeps to the clock by design",
    "services.commander.api": "the commander's Python API: publishes over Zenoh, paces scripted profiles",
    "services.commander.cli": "the commander's command line, on the Python API",
}

#: (module or package, what it (and every module under it) may import although the rules forbid it): why
ALLOWED = {
    ("services.recorder", "rerun"):
        "the recorder's core writes Rerun recordings: Rerun is its output format (no Zenoh, no clock; "
        "no core outside the recorder loads it, which the transitive rule checks)",
    ("services.commander", "services.commander.api"):
        "the package's __getattr__ imports the Python API (a shell) only when ``Commander`` is asked "
        "for, so that loading the commander's core (profiles) loads no Zenoh",
}

BARE_EXCEPTIONS = {"Exception", "ValueError", "KeyError", "RuntimeError", "TypeError", "IndexError",
                   "AssertionError", "NotImplementedError", "OSError", "LookupError", "ArithmeticError"}

#: cores (modules or packages) whose bare raises are left to another part of the work (no "still
#: needed" check: they may go)
BARE_RAISES_LEFT = {
    "shared.faults": "FaultSpec's checks move with the fault tools (issue 9, part 1); faultshim wraps them",
}

#: rank in the planner's pipeline: a listed module imports only listed modules of a lower rank
PLANNER_PIPELINE = {
    "services.planner.qp.stagewise": 0,
    "services.planner.qp.admm_riccati": 1,
    "services.planner.nmpc.model": 2,
    "services.planner.nmpc.gait": 2,
    "services.planner.nmpc.codegen": 2,
    "services.planner.static_balance": 2,
    "services.planner.nmpc.formulation": 3,
    "services.planner.nmpc.stagewise_map": 4,
    "services.planner.nmpc.backends.backend": 5,
    "services.planner.nmpc.backends.osqp": 6,
    "services.planner.nmpc.backends.riccati": 6,
    "services.planner.nmpc.solver": 7,
    "services.planner.core": 8,
    "services.planner.node": 9,
    "services.planner.__main__": 10,
}


# ----------------------------------------------------------------------------- the source as data
@dataclass(frozen=True)
class Import:
    target: str            #: a project module ("shared.config") or a third-party top-level name ("zenoh")
    line: int
    lazy: bool             #: inside a function (runs when called, not when the module is loaded)
    project: bool


@dataclass
class Module:
    name: str
    path: Path
    is_package: bool
    tree: ast.Module
    imports: list[Import]


def _module_name(root: Path, path: Path) -> tuple[str, bool]:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        return ".".join(parts[:-1]), True
    return ".".join(parts), False


def _type_checking_block(node: ast.AST) -> bool:
    return (isinstance(node, ast.If) and isinstance(node.test, (ast.Name, ast.Attribute))
            and ast.unparse(node.test).endswith("TYPE_CHECKING"))


def _import_nodes(tree: ast.Module):
    """(node, lazy) of every Import / ImportFrom, skipping ``if TYPE_CHECKING:`` blocks."""
    def walk(node, lazy):
        for child in ast.iter_child_nodes(node):
            if _type_checking_block(child):
                continue
            if isinstance(child, (ast.Import, ast.ImportFrom)):
                yield child, lazy
            yield from walk(child, lazy or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef,
                                                              ast.Lambda)))
    yield from walk(tree, False)


def load_modules(root: Path = ROOT) -> dict[str, Module]:
    mods: dict[str, Module] = {}
    for top in LAYERS:
        for path in sorted((root / top).rglob("*.py")):
            name, pkg = _module_name(root, path)
            mods[name] = Module(name, path, pkg, ast.parse(path.read_text(), str(path)), [])
    for m in mods.values():
        for node, lazy in _import_nodes(m.tree):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            else:
                base = node.module or ""
                if node.level:                      # relative import
                    pkg = m.name if m.is_package else m.name.rpartition(".")[0]
                    for _ in range(node.level - 1):
                        pkg = pkg.rpartition(".")[0]
                    base = f"{pkg}.{base}" if base else pkg
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in mods else base for a in node.names]
            for t in targets:
                top = t.split(".")[0]
                if top in LAYERS:
                    while t not in mods and "." in t:   # e.g. "shared.robot.MODEL_PATH" -> shared.robot
                        t = t.rpartition(".")[0]
                    imp = Import(t, node.lineno, lazy, True)
                else:
                    imp = Import(top, node.lineno, lazy, False)
                if imp not in m.imports:
                    m.imports.append(imp)
    return mods


def is_shell(name: str) -> bool:
    last = name.rpartition(".")[2]
    return name in SHELLS or (name.startswith("services.") and last in ("node", "__main__"))


def is_core(name: str) -> bool:
    return name.split(".")[0] in ("shared", "services") and not is_shell(name)


def _where(m: Module, line: int) -> str:
    try:
        return f"{m.path.relative_to(ROOT)}:{line}"
    except ValueError:
        return f"{m.path}:{line}"


def _allowed(module: str, what: str) -> bool:
    return any(w == what and (module == m or module.startswith(m + ".")) for m, w in ALLOWED)


# ----------------------------------------------------------------------------- the rules
def layer_violations(mods: dict[str, Module]) -> list[str]:
    out = []
    for m in mods.values():
        own = LAYERS[m.name.split(".")[0]]
        for imp in m.imports:
            if imp.project and LAYERS[imp.target.split(".")[0]] > own and not _allowed(m.name, imp.target):
                out.append(f"{_where(m, imp.line)}: {m.name} (layer {own}) imports {imp.target} "
                           f"(layer {LAYERS[imp.target.split('.')[0]]})")
    return out


def service_violations(mods: dict[str, Module]) -> list[str]:
    out = []
    for m in mods.values():
        parts = m.name.split(".")
        if parts[0] != "services" or len(parts) < 2:
            continue
        for imp in m.imports:
            tp = imp.target.split(".")
            if imp.project and tp[0] == "services" and len(tp) >= 2 and tp[1] != parts[1] \
                    and not _allowed(m.name, imp.target):
                out.append(f"{_where(m, imp.line)}: services.{parts[1]} imports services.{tp[1]} ({imp.target})")
    return out


def _clock_aliases(tree: ast.Module) -> dict[str, str]:
    """Local name -> the module or class it is bound to, for the modules and classes of WALL_CLOCK."""
    out = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name in ("time", "datetime", "asyncio"):
                    out[a.asname or a.name] = a.name
        elif isinstance(node, ast.ImportFrom) and node.module == "datetime":
            for a in node.names:
                if a.name in ("datetime", "date"):
                    out[a.asname or a.name] = f"datetime.{a.name}"
    return out


def clock_uses(tree: ast.Module) -> list[tuple[int, str]]:
    """(line, "time.sleep") of every use of a sleep or of the time of day."""
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module in WALL_CLOCK:
            out += [(node.lineno, f"{node.module}.{a.name}") for a in node.names if a.name in WALL_CLOCK[node.module]]
    aliases = _clock_aliases(tree)
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute):
            owner = ast.unparse(node.value)
            head, _, rest = owner.partition(".")
            if head in aliases:
                full = aliases[head] + (f".{rest}" if rest else "")
                if node.attr in WALL_CLOCK.get(full, ()):
                    out.append((node.lineno, f"{full}.{node.attr}"))
    return out


def _eager_closure(mods: dict[str, Module], name: str) -> dict[str, list[str]]:
    """Every module loaded by importing ``name`` -> the chain that loads it (module-level imports,
    recursively, and every parent package)."""
    seen: dict[str, list[str]] = {}
    todo = [(name, [name])]
    while todo:
        n, chain = todo.pop()
        if n in seen or n not in mods:
            continue
        seen[n] = chain
        parent = n.rpartition(".")[0]
        if parent:
            todo.append((parent, chain + [parent]))
        todo += [(i.target, chain + [i.target]) for i in mods[n].imports if i.project and not i.lazy]
    return seen


def core_violations(mods: dict[str, Module]) -> list[str]:
    out = []
    for m in mods.values():
        if not is_core(m.name):
            continue
        for imp in m.imports:
            if not imp.project and imp.target in BANNED_IN_CORES and not _allowed(m.name, imp.target):
                out.append(f"{_where(m, imp.line)}: core {m.name} imports {imp.target}")
            if imp.project and is_shell(imp.target) and not _allowed(m.name, imp.target):
                out.append(f"{_where(m, imp.line)}: core {m.name} imports the shell {imp.target}")
        for line, what in clock_uses(m.tree):
            if not _allowed(m.name, what):
                out.append(f"{_where(m, line)}: core {m.name} uses {what} (cores never sleep nor read the "
                           f"time of day)")
        for dep, chain in _eager_closure(mods, m.name).items():
            if dep == m.name:
                continue
            if is_shell(dep) and not _allowed(chain[-2], dep):
                out.append(f"{_where(m, 1)}: loading core {m.name} loads the shell {dep} ({' -> '.join(chain)})")
            for imp in mods[dep].imports:
                if not imp.project and not imp.lazy and imp.target in BANNED_IN_CORES \
                        and not _allowed(m.name, imp.target):
                    out.append(f"{_where(m, 1)}: loading core {m.name} loads {imp.target} "
                               f"({' -> '.join(chain)})")
    return out


def raise_violations(mods: dict[str, Module]) -> list[str]:
    out = []
    for m in mods.values():
        if not is_core(m.name) or any(m.name == p or m.name.startswith(p + ".") for p in BARE_RAISES_LEFT):
            continue
        for node in ast.walk(m.tree):
            if not isinstance(node, ast.Raise) or node.exc is None:
                continue
            exc = node.exc
            name = exc.func if isinstance(exc, ast.Call) else exc
            name = name.id if isinstance(name, ast.Name) else None
            abstract = name == "NotImplementedError" and not (isinstance(exc, ast.Call) and exc.args)
            if name in BARE_EXCEPTIONS and not abstract:
                out.append(f"{_where(m, node.lineno)}: core {m.name} raises a bare {name} (use shared/errors.py)")
    return out


def planner_violations(mods: dict[str, Module]) -> list[str]:
    out = []
    for m in mods.values():
        if not m.name.startswith("services.planner."):
            continue
        for imp in m.imports:
            t = imp.target
            if not (imp.project and t.startswith("services.planner.")) or mods[t].is_package:
                continue
            if m.name.startswith("services.planner.qp.") and not t.startswith("services.planner.qp."):
                out.append(f"{_where(m, imp.line)}: generic QP code {m.name} imports {t}")
            if m.name in PLANNER_PIPELINE and t in PLANNER_PIPELINE \
                    and PLANNER_PIPELINE[t] >= PLANNER_PIPELINE[m.name]:
                out.append(f"{_where(m, imp.line)}: {m.name} (pipeline rank {PLANNER_PIPELINE[m.name]}) "
                           f"imports {t} (rank {PLANNER_PIPELINE[t]}): against the pipeline")
    return out


def all_violations(mods: dict[str, Module]) -> list[str]:
    return (layer_violations(mods) + service_violations(mods) + core_violations(mods) + raise_violations(mods)
            + planner_violations(mods))


# ----------------------------------------------------------------------------- the project
@pytest.fixture(scope="module")
def project():
    return load_modules()


def test_no_import_runs_up_the_layers(project):
    assert layer_violations(project) == []


def test_no_service_imports_another_service(project):
    assert service_violations(project) == []


def test_cores_import_no_zenoh_rerun_shell_and_never_sleep_or_read_the_wall_clock(project):
    assert core_violations(project) == []


def test_cores_raise_project_errors_not_bare_builtin_exceptions(project):
    assert raise_violations(project) == []


def test_the_planner_imports_follow_its_pipeline(project):
    assert planner_violations(project) == []


def test_the_rule_tables_name_modules_that_exist(project):
    assert [n for n in PLANNER_PIPELINE if n not in project] == []
    assert [m for m, _ in ALLOWED if m not in project] == []
    assert [n for n in SHELLS if n not in project and n != "shared.ticker"] == []
    cores = [n for n in project if is_core(n)]
    assert "services.planner.nmpc.solver" in cores and "shared.config" in cores
    assert "services.planner.node" not in cores and "shared.transport" not in cores


def test_every_allowed_exception_is_still_needed(project):
    """An exception that no module uses any more is removed from ``ALLOWED``."""
    used = set()
    for (mod, what) in ALLOWED:
        for m in project.values():
            if m.name != mod and not m.name.startswith(mod + "."):
                continue
            if any(i.target == what for i in m.imports) or any(w == what for _, w in clock_uses(m.tree)):
                used.add((mod, what))
    assert set(ALLOWED) == used


# ----------------------------------------------------------------------------- the checker itself
def _tree(tmp_path: Path, files: dict[str, str]) -> dict[str, Module]:
    for rel, text in files.items():
        p = tmp_path / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)
    for top in LAYERS:
        (tmp_path / top).mkdir(exist_ok=True)
    return load_modules(tmp_path)


def test_the_checker_finds_planted_violations(tmp_path):
    mods = _tree(tmp_path, {
        "shared/__init__.py": "",
        "shared/util.py": "def f():\n    from wbmpc.harness import run\n",                # up the layers, lazily
        "shared/clock.py": "import time as t\n\ndef f():\n    t.sleep(0.1)\n    return t.perf_counter()\n",
        "shared/stamp.py": "from datetime import datetime\nNOW = datetime.now()\n",
        "shared/transport.py": "import zenoh\n",
        "shared/glue.py": "from shared.transport import Node\n",                        # core imports a shell
        "shared/deep.py": "import shared.glue\n",                                       # ... transitively
        "shared/bad.py": "def f(x):\n    if x:\n        raise ValueError('x')\n    raise NotImplementedError\n",
        "services/__init__.py": "",
        "services/a/__init__.py": "",
        "services/a/core.py": "from services.b.core import X\nimport rerun as rr\n",
        "services/a/node.py": "import time\nimport zenoh\ntime.sleep(1)\n",            # a shell: allowed
        "services/b/__init__.py": "",
        "services/b/core.py": "X = 1\n",
        "services/planner/__init__.py": "",
        "services/planner/qp/__init__.py": "",
        "services/planner/qp/stagewise.py": "from services.planner.nmpc.formulation import Layout\n",
        "services/planner/nmpc/__init__.py": "",
        "services/planner/nmpc/formulation.py": "from services.planner.nmpc.solver import Nmpc\nLayout = 1\n",
        "services/planner/nmpc/solver.py": "import time\nT = time.perf_counter()\nNmpc = 1\n",
        "wbmpc/__init__.py": "",
        "wbmpc/harness.py": "import time\nimport zenoh\nfrom services.a.core import X\ntime.sleep(0)\n",
    })
    layers, services, cores, planner = (layer_violations(mods), service_violations(mods), core_violations(mods),
                                        planner_violations(mods))
    assert layers == [f"{tmp_path}/shared/util.py:2: shared.util (layer 0) imports wbmpc.harness (layer 2)"]
    assert services == [f"{tmp_path}/services/a/core.py:1: services.a imports services.b (services.b.core)"]
    assert any("shared/clock.py:4: core shared.clock uses time.sleep" in v for v in cores)
    assert any("shared/stamp.py:2: core shared.stamp uses datetime.datetime.now" in v for v in cores)
    assert any("core shared.glue imports the shell shared.transport" in v for v in cores)
    assert any("loading core shared.deep loads the shell shared.transport" in v for v in cores)
    assert any("core services.a.core imports rerun" in v for v in cores)
    assert not any("perf_counter" in v or "services/a/node.py" in v or "solver.py" in v for v in cores)
    assert any("generic QP code services.planner.qp.stagewise imports services.planner.nmpc.formulation" in v
               for v in planner)
    assert any("services.planner.nmpc.formulation (pipeline rank 3) imports services.planner.nmpc.solver (rank 7)"
               in v for v in planner)
    assert len(planner) == 3                      # (the qp module is also against the ranks)
    assert raise_violations(mods) == [f"{tmp_path}/shared/bad.py:3: core shared.bad raises a bare ValueError "
                                      f"(use shared/errors.py)"]


def test_the_checker_accepts_a_clean_tree(tmp_path):
    mods = _tree(tmp_path, {
        "shared/__init__.py": "",
        "shared/config.py": "import math\n",
        "services/__init__.py": "",
        "services/a/__init__.py": "",
        "services/a/core.py": ("import time\nfrom shared.config import math\nfrom shared.errors import E\n\n"
                               "def f():\n    if math:\n        raise E('x')\n    return time.monotonic()\n"),
        "shared/errors.py": "class E(Exception):\n    pass\n",
        "services/a/node.py": "import zenoh\nfrom services.a.core import f\n",
        "wbmpc/__init__.py": "",
        "wbmpc/cli.py": "from services.a.node import zenoh\n",
    })
    assert all_violations(mods) == []
