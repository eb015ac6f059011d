"""The parts Controller.step is read from, each on its own: saturation recovery and the adaptive gain."""

import math

import pytest

from vvdyno_rt.control.adaptive import AdaptiveGain
from vvdyno_rt.control.recovery import SaturationRecovery
from vvdyno_rt.flags import FLAG_SAT_HIGH, FLAG_SAT_LOW

DT, J = 1e-3, 0.25


def rec(tau=0.3, torque=1.0, max_tau=1.0):
    return SaturationRecovery(tau, torque, max_tau, J, DT)


def test_recovery_holds_the_error_at_its_clamp_onset_and_passes_a_reversal():
    r = rec()
    assert r.error(0.5, 0) == 0.5 and not r.active  # free: the error goes through untouched
    assert r.error(1.0, FLAG_SAT_HIGH) == 1.0  # the clamp's first tick: hold from here
    assert r.error(3.0, FLAG_SAT_HIGH) == 1.0 and r.delta == pytest.approx(-2.0)  # growing into the clamp: held
    assert r.error(0.2, FLAG_SAT_HIGH) == 0.2  # a smaller error goes through (the clamp can always be left)
    r.reset()
    assert r.error(-1.0, FLAG_SAT_LOW) == -1.0 and r.error(-4.0, FLAG_SAT_LOW) == -1.0  # the lower clamp, mirrored


def test_recovery_hands_the_held_error_back_at_most_the_torque_limit_per_tick():
    r = rec(tau=0.3, torque=1.0, max_tau=1e3)
    r.error(1.0, FLAG_SAT_HIGH)
    r.error(3.0, FLAG_SAT_HIGH)  # delta -2 rad/s
    step_max = 1.0 * DT / J  # 1 N m of extra dyno torque on the shaft inertia, per tick [rad/s]
    seen = []
    for _ in range(5000):
        before = r.delta
        r.error(3.0, 0)
        seen.append(abs(r.delta - before))
        if not r.active:
            break
    assert not r.active and max(seen) <= step_max + 1e-12
    # exponential at tau where that is gentler than the limit: the first step is min(limit, delta (1 - e^-dt/tau))
    assert seen[0] == pytest.approx(min(step_max, 2.0 * (1 - math.exp(-DT / 0.3))))


def test_recovery_never_slower_than_its_max_time_constant():
    r = rec(tau=0.3, torque=1e-3, max_tau=0.5)  # a tiny torque limit ...
    r.error(0.0, FLAG_SAT_HIGH)
    r.error(20.0, FLAG_SAT_HIGH)  # ... and a large held error (a tip-in the swashplate could not follow)
    for _ in range(1000):  # 1 s = two max time constants
        r.error(20.0, 0)
    # the torque limit alone would hand back 0.004 rad/s in that second; the max time constant makes it
    # |delta| dt / 0.5 s per tick: an exponential at 0.5 s
    assert abs(r.delta) == pytest.approx(20.0 * (1.0 - DT / 0.5) ** 1000, rel=1e-9)
    assert abs(r.delta) < 20.0 * math.exp(-1.99)


def test_recovery_off():
    r = SaturationRecovery(0.0, 1.0, 1.0, J, DT)
    assert r.error(1.0, FLAG_SAT_HIGH) == 1.0 and r.error(5.0, FLAG_SAT_HIGH) == 5.0 and not r.active


def test_adaptive_gain_moves_the_feedback_share_into_its_quadrant_within_bounds():
    a = AdaptiveGain(rate_per_s=0.5, limits=(0.7, 1.4), dt=DT)
    # motoring (U_ff * w > 0): the feedback keeps adding 10 % of U_ff -> theta[1] rises, theta[0] stays
    for _ in range(20_000):
        u_ff = a.scale(0.5, 0.05 * a.theta[1] / 1.0, 100.0)
    assert a.theta[0] == 1.0 and 1.05 < a.theta[1] <= 1.4
    assert u_ff == pytest.approx(0.5 * a.theta[1] / (1 + 0.5 * DT * 0.05 * 0.5 / (0.25 + 1e-4)), rel=1e-3)
    # a feedback that never stops asking for more hits the upper bound, never beyond
    for _ in range(200_000):
        a.scale(0.5, 1.0, 100.0)
    assert a.theta[1] == 1.4
    a.reset()
    assert a.theta == [1.0, 1.0]
    off = AdaptiveGain(0.0, (0.7, 1.4), DT)
    assert off.scale(0.5, 1.0, 100.0) == 0.5 and off.theta == [1.0, 1.0]
