"""The campaign folder: what was asked, every finished run, and the table written from them.

- ``campaign.json``: the spec, its identity hash (spec, cells and the effective config of every
  cell) and the number of runs; written once, by the first ``wbmpc campaign run``;
- ``runs.jsonl``: append-only, one JSON line per finished run, flushed and fsynced as the run
  finishes, so an interruption (Ctrl-C, a kill, a crash of the machine) loses at most the runs in
  progress. A torn last line (a crash while writing) is ignored when read and cut off before the
  next append;
- ``results.parquet``: one row per finished run in campaign order (not the order they finished
  in), written from ``runs.jsonl`` at the end of every ``wbmpc campaign run`` (and by ``report``).
"""
from __future__ import annotations

import json
import os
from pathlib import Path

from shared.errors import WbmpcError
from wbmpc.campaign.run import MEASURED, OUTCOME

CAMPAIGN = "campaign.json"
RUNS = "runs.jsonl"
RESULTS = "results.parquet"


class Store:
    """The campaign folder ``root``."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        self._fh = None

    # ------------------------------------------------------------------ the campaign
    def exists(self) -> bool:
        return (self.root / CAMPAIGN).exists()

    def create(self, meta: dict) -> None:
        self.root.mkdir(parents=True, exist_ok=True)
        tmp = self.root / (CAMPAIGN + ".tmp")
        tmp.write_text(json.dumps(meta, indent=2, default=str) + "\n")
        os.replace(tmp, self.root / CAMPAIGN)
        _fsync_dir(self.root)

    def meta(self) -> dict:
        try:
            return json.loads((self.root / CAMPAIGN).read_text())
        except FileNotFoundError:
            raise WbmpcError(f"{self.root}: no campaign here (no {CAMPAIGN}); start one with "
                             f"`wbmpc campaign run SPEC --out {self.root}`") from None
        except ValueError as e:
            raise WbmpcError(f"{self.root / CAMPAIGN}: not readable: {e}") from None

    # ------------------------------------------------------------------ runs
    def rows(self) -> list[dict]:
        """Every finished run (the first record of a run id wins), in the order they finished."""
        path = self.root / RUNS
        if not path.exists():
            return []
        out, seen = [], set()
        for line in path.read_bytes().split(b"\n"):
            if not line.strip():
                continue
            try:
                row = json.loads(line)
            except ValueError:
                continue             # a torn last line
            if row.get("run_id") not in seen:
                seen.add(row.get("run_id"))
                out.append(row)
        return out

    def open(self) -> None:
        """Open ``runs.jsonl`` for appending (cutting a torn last line off)."""
        path = self.root / RUNS
        if path.exists():
            data = path.read_bytes()
            if data and not data.endswith(b"\n"):
                with open(path, "r+b") as f:
                    f.truncate(data.rfind(b"\n") + 1)
        self._fh = open(path, "ab")

    def append(self, row: dict) -> None:
        """Store one finished run, durably (flushed and fsynced before returning)."""
        self._fh.write((json.dumps(row, allow_nan=True) + "\n").encode())
        self._fh.flush()
        os.fsync(self._fh.fileno())

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None

    # ------------------------------------------------------------------ the table
    def write_table(self) -> Path:
        """``results.parquet`` from ``runs.jsonl``: one row per run in campaign order."""
        import pyarrow as pa
        import pyarrow.parquet as pq
        rows = sorted(self.rows(), key=lambda r: r["index"])
        cols = list(OUTCOME + MEASURED)
        table = pa.table({c: pa.array([r.get(c) for r in rows], type=_type(c, rows)) for c in cols})
        tmp = self.root / (RESULTS + ".tmp")
        pq.write_table(table, tmp)
        os.replace(tmp, self.root / RESULTS)
        return self.root / RESULTS


_INT = {"index", "cell", "replicate", "seed", "admm_iters", "plans", "line_search_rejected", "nmpc_resets"}
_BOOL = {"success", "fell", "self_collision", "cbf"}
_STR = {"run_id", "collision_model", "collision_method", "error", "worker"}


def _type(col: str, rows: list[dict]):
    import pyarrow as pa
    if col in _INT:
        return pa.int64()
    if col in _BOOL:
        return pa.bool_()
    if col in _STR:
        return pa.string()
    return pa.float64()


def read_table(root: str | Path):
    """``results.parquet`` of the campaign folder as a pyarrow Table."""
    import pyarrow.parquet as pq
    return pq.read_table(Path(root) / RESULTS)


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
