"""Gait schedule and knot segmentation of the NMPC."""
import dataclasses

import numpy as np
import pytest

from shared.config import load_stack_config
from shared.errors import WbmpcError
from shared.robot.layout import CONTACTS
from services.planner.nmpc.gait import Gait, knot_times, schedule

GCFG = load_stack_config().planner.nmpc.gait
N, DT = 32, 0.025


def test_standing_when_no_command():
    g = Gait(GCFG)
    g.update(0.0, False)
    s = schedule(g, 0.0, N, DT)
    assert np.all(s.contact == 1) and np.all(s.height == 0)
    np.testing.assert_allclose(s.knots_s, np.arange(N + 1) * DT)


def test_walking_is_periodic_heel_to_toe():
    g = Gait(GCFG)
    g.update(0.0, True)
    T = GCFG.period_s
    ts = np.arange(0.0, 3 * T, 0.001)
    c = np.array([g.contact(t) for t in ts])
    # periodic
    np.testing.assert_array_equal(c[: int(T * 1000)], c[int(T * 1000): 2 * int(T * 1000)])
    for side in ("left", "right"):
        heel, toe = CONTACTS.index(f"{side}_heel"), CONTACTS.index(f"{side}_toe")
        lift_h = ts[1:][(c[:-1, heel] == 1) & (c[1:, heel] == 0)]
        lift_t = ts[1:][(c[:-1, toe] == 1) & (c[1:, toe] == 0)]
        land_h = ts[1:][(c[:-1, heel] == 0) & (c[1:, heel] == 1)]
        land_t = ts[1:][(c[:-1, toe] == 0) & (c[1:, toe] == 1)]
        assert len(lift_h) >= 2 and len(land_t) >= 2
        # the heel lifts before the toe (toe-off) and lands before it (heel strike)
        for a, b, lag in ((lift_h, lift_t, GCFG.heel_lead), (land_h, land_t, GCFG.toe_lag)):
            for t in a[:2]:
                nxt = b[b > t]
                assert nxt[0] - t == pytest.approx(lag * T, abs=2e-3)
    # never both feet fully in the air
    left = c[:, [0, 1]].max(axis=1)
    right = c[:, [2, 3]].max(axis=1)
    assert np.all(np.maximum(left, right) == 1)


def test_start_with_left_foot_down_and_swing_heights():
    g = Gait(GCFG)
    g.update(1.0, True)
    assert np.all(g.contact(1.0)[[0, 1]] == 1)           # left heel and toe down at the start
    ts = np.arange(1.0, 1.0 + GCFG.period_s, 0.001)
    h = np.array([g.height(t) for t in ts])
    c = np.array([g.contact(t) for t in ts])
    assert np.all(h[c == 1] == 0)
    assert h.max() == pytest.approx(GCFG.swing_height, rel=1e-3)
    assert np.all(h >= 0)


def test_knots_are_snapped_onto_contact_switches_with_fixed_n():
    g = Gait(GCFG)
    g.update(0.0, True)
    for t0 in (0.0, 0.013, 0.2, 0.377):
        knots = knot_times(g, t0, N, DT)
        assert len(knots) == N + 1 and knots[0] == 0 and knots[-1] == pytest.approx(N * DT)
        assert np.all(np.diff(knots) >= GCFG.min_dt_fraction * DT - 1e-12)
        sw = [t - t0 for t in g.switch_times(t0, t0 + N * DT)]
        on_knot = [np.min(np.abs(knots - s)) < 1e-9 for s in sw]
        assert sum(on_knot) >= 0.75 * len(sw), (sw, knots)
        s = schedule(g, t0, N, DT)
        # the schedule's contact per interval equals the gait at the interval midpoint
        mids = t0 + 0.5 * (s.knots_s[:-1] + s.knots_s[1:])
        np.testing.assert_array_equal(s.contact, np.array([g.contact(t) for t in mids]))


def test_stop_at_a_foot_strike_then_stand():
    g = Gait(GCFG)
    g.update(0.0, True)
    g.update(0.5, False)
    assert g.t_stop is not None and g.t_stop > 0.5
    assert np.all(g.contact(g.t_stop + 1e-6) == 1)
    g.update(g.t_stop + 0.01, False)
    assert not g.walking


def test_a_walk_goes_on_until_the_base_has_settled():
    g = Gait(GCFG)
    g.update(0.0, True, 0.3, (0.3, 0.0, 0.0))
    t = 0.0
    while t < 0.5:                                 # the command has ended, the base still moves
        t += 0.01
        g.update(t, False, 0.0, (0.3, 0.0, 0.0))
        assert g.walking and g.t_stop is None
    while t < 0.5 + 10 * GCFG.settle_time_s and g.t_stop is None:
        t += 0.01
        g.update(t, False, 0.0, (0.0, 0.0, 0.0))   # slowed down: the walk ends at a foot strike
    assert g.t_stop is not None and g.t_stop > t
    assert t == pytest.approx(0.5 + GCFG.settle_time_s * np.log(0.3 / GCFG.settle_speed), abs=0.011)
    g.update(g.t_stop + 0.01, False, 0.0, (0.0, 0.0, 0.0))
    assert not g.walking


def test_a_push_starts_stepping_from_standing_and_it_ends_once_settled():
    m = GCFG.push_step_margin
    assert GCFG.push_step
    g = Gait(GCFG)
    t = 0.0
    for k in range(100):                           # standing, the capture point inside the margin
        t = k * 0.01
        g.update(t, False, 0.0, (0.05, -0.05, 0.5), m + 0.001)
        assert not g.walking
    t += 0.01
    g.update(t, False, 0.0, (0.2, 0.0, 0.0), m - 0.001)   # pushed: nearer to the edge than the margin
    assert g.walking and g.t_stop is None
    assert g.t_start == pytest.approx(t - GCFG.toe_lag * GCFG.period_s)   # stepping in place
    while t < 10 and g.walking:                    # the steps stopped the base: the walk ends
        t += 0.01
        g.update(t, False, 0.0, (0.0, 0.0, 0.0), None)
    assert not g.walking and t < 0.5 + 10 * GCFG.settle_time_s
    # leading with the left foot: half a cycle on, the left heel lifting first
    g = Gait(GCFG)
    g.update(0.0, False, 0.0, (0.0, 0.2, 0.0), m - 0.001, lead="left")
    assert g.t_start == pytest.approx(-(0.5 + GCFG.toe_lag) * GCFG.period_s)
    heel = {s: CONTACTS.index(f"{s}_heel") for s in ("left", "right")}
    c = g.contact(0.02)
    assert c[heel["left"]] == 0 and c[heel["right"]] == 1
    with pytest.raises(WbmpcError, match="lead"):
        g.update(1.0, False, lead="front")
    # switched off, or no margin given: nothing starts
    g = Gait(dataclasses.replace(GCFG, push_step=False))
    g.update(0.0, False, 0.0, (1.0, 0.0, 0.0), -1.0)
    assert not g.walking
    g = Gait(GCFG)
    g.update(0.0, False, 0.0, (1.0, 0.0, 0.0))
    assert not g.walking


def test_settled_is_a_low_pass_of_the_base_velocity_and_yaw_rate():
    tc = GCFG.settle_time_s
    g = Gait(GCFG)
    assert not g.settled(0.0, 0.0, 0.3, 0.0)       # the first sample is taken as it is
    t, ok = 0.0, False
    while t < 10 * tc and not ok:
        t += 0.01
        ok = g.settled(t, 0.0, 0.0, 0.0)
    # a first-order lag from 0.3 m/s to 0 crosses settle_speed after tc ln(0.3 / settle_speed)
    assert t == pytest.approx(tc * np.log(0.3 / GCFG.settle_speed), abs=0.011)
    g = Gait(GCFG)
    g.settled(0.0, 0.0, 0.0, 0.0)
    assert g.settled(0.01, 0.3, 0.0, 0.0)          # a short jolt of speed does not count
    # the sway of stepping in place (+-2.5 x the thresholds, 0.6 s cycle) averages out ...
    t, swaying = 0.01, []
    while t < 20 * tc:
        t += 0.01
        s = np.sin(2 * np.pi * t / 0.6)
        swaying.append(g.settled(t, 0.0, 2.5 * GCFG.settle_speed * s, 2.5 * GCFG.settle_yaw_rate * s))
    assert all(swaying[len(swaying) // 2:])
    # ... a steady drift or turn does not
    for v in ((2 * GCFG.settle_speed, 0.0, 0.0), (0.0, 0.0, 2 * GCFG.settle_yaw_rate)):
        g = Gait(GCFG)
        g.settled(0.0, 0.0, 0.0, 0.0)
        ok = [g.settled(k * 0.01, *v) for k in range(1, int(3 * tc / 0.01))]
        assert not ok[-1]
    # the filter follows time, not the number of calls
    a, b = Gait(GCFG), Gait(GCFG)
    a.settled(0.0, 0.5, 0.0, 0.0)
    b.settled(0.0, 0.5, 0.0, 0.0)
    a.settled(tc, 0.0, 0.0, 0.0)
    for k in range(1, 101):
        b.settled(k * tc / 100, 0.0, 0.0, 0.0)
    assert a._v_f[0] == pytest.approx(0.5 * np.exp(-1.0), rel=1e-9)
    assert b._v_f[0] == pytest.approx(0.5 * np.exp(-1.0), rel=1e-9)


def test_period_adapts_to_the_commanded_speed_and_keeps_the_phase():
    g = Gait(GCFG)
    assert g.period_for(0.0) == GCFG.period_s and g.period_for(GCFG.adapt_speed_lo) == GCFG.period_s
    assert g.period_for(GCFG.adapt_speed_hi) == pytest.approx(GCFG.period_min_s)
    assert g.period_for(5.0) == pytest.approx(GCFG.period_min_s)
    mid = 0.5 * (GCFG.adapt_speed_lo + GCFG.adapt_speed_hi)
    assert g.period_for(mid) == pytest.approx(0.5 * (GCFG.period_s + GCFG.period_min_s))
    g.update(0.0, True, 0.3)
    g.update(1.23, True, 0.3)
    before = g.contacts([1.23 + 1e-4]), g.heights([1.23 + 1e-4])
    g.update(1.23, True, 1.2)                       # faster: shorter cycle from here on
    assert g.T == pytest.approx(GCFG.period_min_s)
    after = g.contacts([1.23 + 1e-4]), g.heights([1.23 + 1e-4])
    np.testing.assert_array_equal(before[0], after[0])
    np.testing.assert_allclose(before[1], after[1], atol=1e-3)
    sw = g.switch_times(1.23, 1.23 + 2 * g.T)
    assert len(sw) >= 8 and np.all(np.diff(sw) < GCFG.period_min_s)
