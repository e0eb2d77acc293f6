"""The benchmark commands run and write the JSON keys the README documents (figures are not checked)."""
import json

import pytest

from wbmpc.cli import main

#: bench qp, bench planner and bench push-collision run in process (lockstep, no stack, no port)
pytestmark = pytest.mark.inprocess_cli


def test_bench_qp_writes_every_backend_and_case(tmp_path, capsys):
    out = tmp_path / "qp.json"
    assert main(["bench", "qp", "--case", "N32", "--admm-iters", "2", "5", "--ticks", "3", "--warmup", "2",
                 "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    for backend in ("osqp", "riccati", "riccati_scaled", "osqp_paper"):
        assert set(r[backend]) == {"N32_K2", "N32_K5"}
        for case in r[backend].values():
            for key in ("factor_ms", "iter_ms", "total_ms"):
                assert set(case[key]) == {"median", "p90"} and case[key]["median"] > 0
            assert case["primal_res"] >= 0 and case["dual_res"] >= 0
            # the common-ground dual residual: for the backends on the stagewise QP, not the paper form
            assert (case["dual_res_ls"] is None) == (backend == "osqp_paper")
            assert backend == "osqp_paper" or case["dual_res_ls"] > 0
    assert r["size"]["N32"]["paper_variables"] == 2004
    assert r["riccati_precision"] == "single"          # the planner's default
    for backend in ("riccati", "riccati_scaled"):
        assert all(c["assembly_ms"]["median"] > 0 for c in r[backend].values())
    printed = capsys.readouterr().out
    assert "total ratio osqp / riccati" in printed and "osqp / riccati_scaled" in printed
    assert "dual (LS)" in printed and "Riccati x-update in single" in printed
    assert all(r[b][c]["step_error"] is None for b in r if b in ("osqp", "riccati") for c in r[b])   # no --exact
    assert main(["bench", "qp", "--case", "N32", "--admm-iters", "2", "--ticks", "2", "--warmup", "2",
                 "--precision", "double", "--exact", "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert r["riccati_precision"] == "double"
    # --exact: every backend's step against the converged solution of the same QP
    assert r["exact_reference"]["N32"]["iterations"] > 1000
    for backend in ("osqp", "riccati", "riccati_scaled", "osqp_paper"):
        assert 0.0 < r[backend]["N32_K2"]["step_error"] < float("inf")
    assert "step errors against each QP solved by" in capsys.readouterr().out


def test_bench_planner_reports_the_backend(tmp_path):
    out = tmp_path / "planner.json"
    assert main(["bench", "planner", "--qp", "riccati", "--ticks", "5", "--warmup", "2", "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert r["qp_backend"] == "riccati" and r["ticks"] == 5 and r["n_variables"] == 2004
    for key in ("qp_data_ms", "qp_step_ms", "line_search_ms", "total_ms", "cpu_ms"):
        assert set(r[key]) == {"mean", "std", "median", "p10", "p90"}
    assert r["cpu_ms"]["median"] > 0.0          # thread CPU time of the plan call, measured per tick
    # the tick's time in compiled code: derivatives + QP solver = compiled, a part of the tick
    d, qn, c, t = (r[k]["mean"] for k in ("derivatives_ms", "qp_native_ms", "compiled_ms", "total_ms"))
    assert d > 0 and qn > 0 and c == pytest.approx(d + qn) and c < t
    assert r["compiled_share"] == pytest.approx(c / t) and 0 < r["compiled_share"] < 1
    # the machine's speed in the same command: one mj_step of the plant standing on its four contacts
    h = r["host_mj_step_us"]
    assert 0.0 < h["min"] <= h["median"] < 1e4 and h["contacts"] == 4 and h["fell"] is False


def test_bench_push_collision_runs_the_three_ways_and_writes_plot_recordings_and_table(tmp_path, capsys):
    """Fig. 7's command, shortened to 0.3 s after the push: one row per way, each with its plant foot
    distances, a recording and the plot; only the CBF way's plans carry a CBF margin."""
    import pytest
    from pathlib import Path
    out, js = tmp_path / "fig7", tmp_path / "fig7.json"
    assert main(["bench", "push-collision", "--t-end", "2.13", "--force", "90", "--admm-iters", "20",
                 "--out", str(out), "--json", str(js)]) == 0
    r = json.loads(js.read_text())
    assert r["force_n"] == pytest.approx(90.0) and r["at_s"] == 1.83 and r["collision"] == "full"
    assert r["admm_iters"] == 20
    assert [row["way"] for row in r["rows"]] == ["admm", "admm+cbf", "barrier"]
    for row in r["rows"]:
        t, d = row["t_s"], row["foot_distance_m"]
        assert len(t) == len(d) > 2000 and abs(t[-1] - 2.13) < 0.01
        assert row["plans"] >= 200
        assert row["min_foot_distance_after_push_cm"] == pytest.approx(100 * min(
            x for s, x in zip(t, d) if s >= 1.83))
        rrd = Path(row["recording"])
        assert rrd.parent == out and rrd.stat().st_size > 10_000
    assert [row["plan_cbf_min"] is not None for row in r["rows"]] == [False, True, False]
    assert (out / "foot_distance.png").stat().st_size > 10_000
    text = capsys.readouterr().out
    assert "push 90 N for 0.1 s at 1.83 s, full model, 20 ADMM iterations, lockstep" in text and "barrier" in text


def test_bench_push_collision_bad_input_is_an_error_that_names_it(tmp_path, capsys):
    assert main(["bench", "push-collision", "--scenario", "scenarios/walk_forward.yaml"]) == 2
    assert "exactly one push event, found 0" in capsys.readouterr().err
    assert main(["bench", "push-collision", "--t-end", "1.5"]) == 2
    assert "must go on past the push at 1.83 s" in capsys.readouterr().err
