"""The benchmark commands run and write the JSON keys the README documents (figures are not checked)."""
import json

from wbmpc.cli import main


def test_bench_qp_writes_every_backend_and_case(tmp_path, capsys):
    out = tmp_path / "qp.json"
    assert main(["bench", "qp", "--case", "N32", "--admm-iters", "2", "5", "--ticks", "3", "--warmup", "2",
                 "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    for backend in ("osqp", "riccati", "osqp_paper"):
        assert set(r[backend]) == {"N32_K2", "N32_K5"}
        for case in r[backend].values():
            for key in ("factor_ms", "iter_ms", "total_ms"):
                assert set(case[key]) == {"median", "p90"} and case[key]["median"] > 0
            assert case["primal_res"] >= 0 and case["dual_res"] >= 0
    assert r["size"]["N32"]["paper_variables"] == 2004
    assert "total ratio osqp / riccati" in capsys.readouterr().out


def test_bench_planner_reports_the_backend(tmp_path):
    out = tmp_path / "planner.json"
    assert main(["bench", "planner", "--qp", "riccati", "--ticks", "5", "--warmup", "2", "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert r["qp_backend"] == "riccati" and r["ticks"] == 5 and r["n_variables"] == 2004
    for key in ("qp_data_ms", "qp_step_ms", "line_search_ms", "total_ms", "cpu_ms"):
        assert set(r[key]) == {"mean", "std", "median", "p10", "p90"}
    assert r["cpu_ms"]["median"] > 0.0          # thread CPU time of the plan call, measured per tick
