"""The recorder replay tool's message handling (wbmpc/recorder_replay.py): lockstep setpoints grouped
into realtime windows, loops moved on in time and sequence numbers; real messages, encoded and
decoded as on the wire."""
import numpy as np

from shared.messages import Diag, Plan, Setpoint, decode
from test_recorder import make_plan, make_setpoint, standing_states
from wbmpc.recorder_replay import _shift, _windows

KEY = "wbmpc/humanoid/setpoint"


def test_lockstep_setpoints_become_windows_of_the_next_ticks():
    states = standing_states(12)
    sps = [make_setpoint(s, i) for i, s in enumerate(states)]
    sps = [Setpoint(**{**sp.__dict__, "tau_ff": np.full(18, float(i))}) for i, sp in enumerate(sps)]
    plan = make_plan(states[0])
    msgs = [(sp.t_ns, KEY, sp) for sp in sps[:6]] + [(states[6].t_ns, "p", plan)] + \
        [(sp.t_ns, KEY, sp) for sp in sps[6:]]
    out = _windows(msgs, 5)
    windows = [m for _, k, m in out if k == KEY]
    assert [w.t_ns for w in windows] == [sps[0].t_ns, sps[5].t_ns, sps[10].t_ns]
    assert [w.ticks for w in windows] == [5, 5, 2]                 # the last one: what was left
    w = decode(windows[1].encode())                                 # valid on the wire
    assert w.step_ns == 1_000_000 and np.array_equal(w.ahead[:, 2, 0], [6, 7, 8, 9])
    assert np.array_equal(w.tau_ff, sps[5].tau_ff)
    assert sum(1 for _, k, _ in out if k == "p") == 1               # other messages pass through


def test_a_loop_is_moved_on_in_time_and_sequence_numbers():
    s = standing_states(1)[0]
    plan = make_plan(s, seq=3)
    moved = decode(_shift(plan, 60_000_000_000, 1000).encode())
    assert moved.t_ns == plan.t_ns + 60_000_000_000 and moved.seq == 1003
    assert moved.t_start_ns == plan.t_start_ns + 60_000_000_000
    later = Plan(**{**plan.__dict__, "t_start_ns": plan.t_ns + 5_000_000})
    assert _shift(later, 7, 0).t_start_ns == plan.t_ns + 5_000_007
    d = Diag(seq=1, t_ns=5, service="planner", values={"plans": 2})
    assert _shift(d, 10, 2).t_ns == 15 and _shift(d, 10, 2).seq == 3
    sp = make_setpoint(s, 4)
    assert _shift(sp, 10, 100).plan_seq == sp.plan_seq + 100
