"""The step objects and the guards they use are pure: no Zenoh, Rerun, transport or wall clock."""
import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
PURE = ("services/planner/step.py", "services/planner/core.py", "services/interpolator/step.py",
        "services/interpolator/core.py", "services/motor_sim/step.py", "services/motor_sim/plant.py",
        "shared/ordering.py", "shared/notes.py", "services/recorder/policy.py")
BANNED = ("zenoh", "rerun", "time", "threading", "shared.transport", "shared.ticker", "wbmpc")


def imports(path: Path) -> set[str]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            out.add(node.module)
    return out


@pytest.mark.parametrize("rel", PURE)
def test_pure_module_imports_no_middleware_and_no_clock(rel):
    bad = {m for m in imports(REPO / rel) if any(m == b or m.startswith(b + ".") for b in BANNED)}
    assert not bad, f"{rel} imports {sorted(bad)}"


def test_the_check_sees_a_banned_import(tmp_path):
    p = tmp_path / "x.py"
    p.write_text("import numpy\nfrom time import monotonic\nimport zenoh.ext\n")
    assert {"time", "zenoh.ext"} <= imports(p)
