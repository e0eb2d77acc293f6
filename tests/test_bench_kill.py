"""`wbmpc bench kill`: the summary of its tries (pure), its argument checks, and one real try
(the supervised realtime stack, slow)."""
import json

import pytest

from shared.errors import WbmpcError
from wbmpc.bench_kill import KillBench, summarize


def test_summary_counts_the_tries_made_and_takes_medians_over_them():
    rows = [{"try": 1, "fell": False, "restarted": True, "walks_again": True, "hold_sim_s": 0.11,
             "in_use_sim_s": 2.0, "speed_at_new_plan": 0.01},
            {"try": 2, "fell": True, "restarted": True, "walks_again": None, "hold_sim_s": 0.13,
             "in_use_sim_s": None},
            {"try": 3, "skipped": True, "why": "down before the kill", "hold_sim_s": 9.0},
            {"try": 4, "fell": False, "restarted": True, "walks_again": False, "hold_sim_s": 0.12,
             "in_use_sim_s": 4.0, "speed_at_new_plan": 0.03}]
    r = summarize(rows)
    assert (r["made"], r["skipped"], r["stayed_up"], r["restarted"], r["walked_again"]) == (3, 1, 2, 3, 1)
    assert r["median"]["hold_sim_s"] == pytest.approx(0.12)           # the skipped try's 9.0 is not in
    assert r["median"]["in_use_sim_s"] == pytest.approx(3.0)          # a missing figure is left out
    assert r["median"]["speed_at_new_plan"] == pytest.approx(0.02)
    assert r["median"]["hold_wall_s"] is None


@pytest.mark.parametrize("kw, match", [({"tries": 0}, "--tries"), ({"walk": 9.0}, "--walk"),
                                       ({"lead_s": (3.0, 1.0)}, "--lead"), ({"check_s": 0.5}, "--check-s")])
def test_bad_arguments_are_errors_that_name_them(kw, match):
    args = dict(tries=1, walk=0.0, seed=0, base_port=None, config=None, sets=(), lead_s=(2.0, 4.0),
                check_vx=0.3, check_s=3.0, restart_timeout_s=60.0, start_timeout_s=120.0, say=print)
    args.update(kw)
    with pytest.raises(WbmpcError, match=match):
        KillBench(**args)


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_bench_kill_one_try_holds_restarts_the_planner_and_times_both(tmp_path, base_port):
    from wbmpc.cli import main
    out = tmp_path / "kill.json"
    assert main(["bench", "kill", "--tries", "1", "--lead", "1", "1.5", "--check-s", "2",
                 "--restart-timeout", "240", "--base-port", str(base_port), "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert r["made"] == 1 and r["restarted"] == 1
    row = r["rows"][0]
    assert row["new_planner_pid"] != row["planner_pid"]
    assert row["fell"] is False, row                   # standing: the stance hold keeps it up
    hold = r["hold_after_s"] + r["hold_blend_s"]
    # the full hold comes hold_after + blend after the start of the last plan the interpolator
    # followed (a starved interpolator makes it a little later); earlier, but not before hold_after,
    # when that plan came after the one before had gone stale (the blend counts stale time only, and
    # it had begun: seen once on a loaded CI machine, 0.095 s); from the kill it is at most that
    # (less when that plan was already old at the kill), plus this session's lag
    assert r["hold_after_s"] - 0.005 <= row["hold_after_last_plan_sim_s"] <= hold + 0.1
    assert row["followed_plan_seq"] is not None and row["followed_plan_seq"] <= row["last_plan_seq"]
    assert 0 < row["hold_sim_s"] <= hold + 0.1
    assert row["new_plan_t0_sim_s"] > hold and row["in_use_sim_s"] >= row["new_plan_t0_sim_s"]
    assert isinstance(row["walks_again"], bool) and row["check_sim_s"] > 1.0 and row["realtime_factor"] > 0
