"""`wbmpc table delay`: its cells (a run that falls stops soon after the fall) and its table."""
import json

import pytest

from shared.errors import WbmpcError
from wbmpc.table import CASES, FALL_TAIL_S, markdown, parse_case, run_cell


def test_cases_by_name_or_as_numbers_and_a_bad_one_is_an_error():
    assert parse_case("fwd0.8") == ("fwd0.8", CASES["fwd0.8"])
    assert parse_case("0.3,0,0.5") == ("0.3,0,0.5", (0.3, 0.0, 0.5))
    with pytest.raises(WbmpcError, match="vx,vy,wz"):
        parse_case("fast")


def test_the_table_has_a_row_per_case_and_compensation_and_a_column_per_delay():
    rows = [{"case": "fwd0.5", "delay_s": 0.0, "compensation": "predict", "fell": False, "err_v": 0.031,
             "err_wz": 0.004, "fall_t_s": None},
            {"case": "fwd0.5", "delay_s": 0.03, "compensation": "interpolate", "fell": True, "fall_t_s": 0.66}]
    text = markdown(rows, ["fwd0.5"], [0.0, 0.03], ["interpolate", "predict"])
    lines = text.splitlines()
    assert lines[0] == "| case | compensation | 0 ms | 30 ms |"
    assert lines[2] == "| fwd0.5 | interpolate |  | **fell** (0.7 s) |"
    assert lines[3] == "| fwd0.5 | predict | ok 0.03 / 0.00 |  |"


def test_a_run_that_falls_stops_shortly_after_the_fall():
    # forward 0.5 m/s with 40 ms of delay and the interpolation only: falls within a second
    job = {"case": "fwd0.5", "command": CASES["fwd0.5"], "delay": 0.04, "comp": "interpolate",
           "duration": 3.0, "height": 0.65, "config": None, "sets": ("planner.nmpc.qp_backend=riccati",)}
    r = run_cell(job)
    assert r["fell"] and 0.2 < r["fall_t_s"] < 2.0
    assert r["sim_s"] == pytest.approx(r["fall_t_s"] + FALL_TAIL_S, abs=0.002)


def test_the_command_prints_the_table_and_writes_every_cell(tmp_path, capsys):
    from wbmpc.cli import main
    out = tmp_path / "cells.json"
    assert main(["table", "delay", "--qp", "riccati", "--cases", "0,0,0", "--delays", "0.01",
                 "--compensation", "predict", "--duration", "0.3", "--json", str(out)]) == 0
    cells = json.loads(out.read_text())
    assert [(c["case"], c["delay_s"], c["compensation"], c["fell"]) for c in cells] == [("0,0,0", 0.01, "predict", False)]
    text = capsys.readouterr()
    assert "| 0,0,0 | predict | ok " in text.out and "[1/1," in text.err
