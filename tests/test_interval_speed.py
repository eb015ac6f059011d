"""The interval speed estimator (control/interval_speed.py): the feedback's speed from a rounding encoder.

Against a rigid-shaft plant integrated here (J_shaft dw/dt = T_veh + K x dP/dP_nom - b w, a first-order swashplate,
an encoder that rounds to r one sample late, as the emulator's cell does), open loop so the estimator alone is
judged: it stays inside the reading's interval, it beats the reading's own error, it learns a K mismatch as a bias,
and a held sample does not pin it to an old interval. Then the config's rules and the closed loop in the sim.
"""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vvdyno_rt.config import ConfigError, load_config
from vvdyno_rt.control.interval_speed import IntervalSpeed
from vvdyno_rt.control.params import IntervalSpeedParams
from vvdyno_rt.units import RPM_RAD_S

DT = 1e-3
J, K, A, B, DP = 0.25, 126.5, 5.6, 0.07, 1.45e7
R = 0.1 * RPM_RAD_S  # the encoder's step


def _est(k_model=K, **kw):
    return IntervalSpeed(IntervalSpeedParams(resolution_rad_s=R, **kw), j_shaft=J, k_nm_per_u=k_model, a_rad_s=A,
                         damping_nms_per_rad=B, dp_nominal_pa=DP, dt=DT)


def _plant(n, k_true=K, seed=0):
    """(u sent, T_veh, w_true, w_meas) for n ticks: T_veh a tip-in and a sine, U balancing it as a feedforward
    would plus a square wave and a sine (so the shaft accelerates, up to ~5 resolution steps a tick), the reading
    round(w / R) R of the previous tick (the emulator's cell: delay_samples 1)."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * DT
    t_veh = 20.0 + 15.0 * np.tanh((t - 1.0) / 0.2) + 8.0 * np.sin(2 * np.pi * 1.3 * t)
    u = -t_veh / K + 0.01 * np.sign(np.sin(2 * np.pi * 0.4 * t)) + 0.005 * np.sin(2 * np.pi * 3.1 * t)
    u += 0.0005 * rng.standard_normal(n)
    w = np.empty(n)
    x, wk = u[0], 100.0
    for k in range(n):
        w[k] = wk
        x += (1 - math.exp(-A * DT)) * (u[k] - x)
        wk += DT * (t_veh[k] + k_true * x - B * wk) / J
    meas = np.round(np.concatenate([[w[0]], w[:-1]]) / R) * R
    return u, t_veh, w, meas


def _run(est, u, t_veh, meas, fresh=None):
    """The estimator's state is the speed at the reading's sample (w[k-1] at tick k): what moved the shaft into
    that sample is T_veh and the command of tick k-2 (in the controller, the observer's T_veh is in the reading's
    time too, and the command is the last one sent: one tick more recent, which the slow swashplate hardly sees)."""
    out = np.empty(len(u))
    est.reset(meas[0], u[0])
    for k in range(len(u)):
        j = max(k - 2, 0)
        out[k] = est.step(meas[k], t_veh[j], u[j], DP, True if fresh is None else bool(fresh[k]))
    return out


@pytest.mark.parametrize("pull, ratio", [(20.0, 0.15), (100.0, 0.3)], ids=["pull 20", "pull 100 (default)"])
def test_tracks_the_true_speed_far_better_than_the_reading(pull, ratio):
    """The pull to the reading's centre lets some of its rounding back in (the shipped 100 rad/s: ~0.24x the
    reading's error open loop; in closed loop it bought more than it cost: bench/bench_interval_speed.py)."""
    u, t_veh, w, meas = _plant(6000)
    est = _est(pull_rad_s=pull)
    e = _run(est, u, t_veh, meas)
    w_late = np.concatenate([[w[0]], w[:-1]])  # the reading's time: the estimate refers to the same sample
    err_reading = np.std((meas - w_late)[500:])
    err_est = np.std((e - w_late)[500:])
    assert err_reading > 0.25 * R  # the rounding: ~R / sqrt(12)
    assert err_est < ratio * err_reading, (err_est, err_reading)
    assert 0 < est.clamped < est.n  # the interval did correct some predictions, not all


def test_a_k_mismatch_is_learned_as_a_bias_and_the_reading_still_bounds_the_estimate():
    """The plant's K 15 % below the model's: the clamp's corrections move the bias to the mean missing torque
    (K_model - K_true) x (the swashplate's mean). The mismatch is multiplicative and the bias is one number, so where
    U moves the prediction rides the interval's edge: the estimate is then about as far from the truth as the
    reading is (not better), and never much worse -- the interval bounds it (a limit: bench/bench_interval_speed.py
    measures what a K error costs in closed loop)."""
    u, t_veh, w, meas = _plant(20000, k_true=0.85 * K)
    est = _est()
    e = _run(est, u, t_veh, meas)
    missing = (0.85 * K - K) * np.mean(u[-5000:])  # ~ +5.2 N m: the model's dyno torque is too strong (U < 0)
    assert missing > 3.0
    assert est.bias == pytest.approx(missing, rel=0.15), (est.bias, missing)
    w_late = np.concatenate([[w[0]], w[:-1]])
    err, err_reading = np.std((e - w_late)[-5000:]), np.std((meas - w_late)[-5000:])
    assert err < 1.5 * err_reading, (err, err_reading)
    assert est.clamped > 0.2 * est.n  # (it does ride the edge: the correction is working, not idle)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.floats(-500, 500), st.floats(-300, 300), st.floats(-1, 1), st.floats(0, 3e7),
                          st.booleans()), min_size=1, max_size=40),
       st.floats(0.0, 0.05))
def test_a_fresh_estimate_is_never_outside_the_readings_interval(seq, noise_rpm):
    """Whatever the model predicts (an absurd torque, a wrong K, a speed jump), after a fresh sample the estimate is
    within resolution / 2 (+ 3 sigma of the encoder's noise) of that reading: the reading bounds it, always."""
    est = _est(noise_std_rad_s=noise_rpm * RPM_RAD_S)
    est.reset(seq[0][0], 0.0)
    h = 0.5 * R + 3.0 * noise_rpm * RPM_RAD_S
    for w_meas, t_veh, u, dp, fresh in seq:
        out = est.step(w_meas, t_veh, u, dp, fresh)
        assert math.isfinite(out)
        if fresh:
            assert abs(out - w_meas) <= h * (1 + 1e-12) + 1e-12
        assert abs(est.bias) <= K  # a broken model's "bias" stops at the dyno's full-scale torque


def test_a_held_sample_is_predicted_through_not_clamped_to_its_old_interval():
    """Every other cell sample missing (the bus): the held reading is the previous tick's; clamping to it would
    pull the estimate back a tick on a ramp. Told it is held, the estimator predicts through and stays as good."""
    u, t_veh, w, meas = _plant(6000)
    held = meas.copy()
    held[1::2] = held[0::2][: len(held[1::2])]  # odd ticks repeat the even tick's reading
    fresh = np.arange(6000) % 2 == 0
    w_late = np.concatenate([[w[0]], w[:-1]])
    told = _run(_est(), u, t_veh, held, fresh)
    blind = _run(_est(), u, t_veh, held)
    e_told = np.std((told - w_late)[500:])
    e_blind = np.std((blind - w_late)[500:])
    assert e_told < 0.7 * e_blind, (e_told, e_blind)
    assert e_told < 0.35 * np.std((meas - w_late)[500:])


def test_reset_starts_at_the_reading_and_a_resume_keeps_the_bias():
    est = _est()
    est.reset(50.0, -0.2)
    est.bias = 3.0
    est.reset(60.0, -0.1, keep_bias=True)
    assert (est.w, est.x, est.bias) == (60.0, -0.1, 3.0)
    est.reset(60.0, -0.1)
    assert est.bias == 0.0


def _cfg(*sets):
    return load_config(["config/paper-rig.yaml", "config/noise-aware.yaml"], list(sets))


def test_config_rules_name_the_field():
    with pytest.raises(ConfigError, match="speed_filter_rad_s must be null"):
        _cfg("controller.sensors.speed_estimator=interval", "controller.sensors.speed_filter_rad_s=400")
    with pytest.raises(ConfigError, match="speed_resolution_rpm > 0"):
        _cfg("controller.sensors.speed_estimator=interval", "controller.sensors.speed_filter_rad_s=null",
             "controller.sensors.speed_resolution_rpm=0")
    with pytest.raises(ConfigError, match="speed_estimator"):
        _cfg("controller.sensors.speed_estimator=kalman")


def test_closed_loop_it_keeps_the_encoder_steps_off_the_swashplate_without_a_low_pass():
    """The sim, 40 s of UDDS x 0.65, noise-aware's feedback (omega_n 220 rad/s) fed three speeds: the raw reading (its
    0.1 rpm steps go through the feedback's high-frequency gain into the dyno torque, which the vehicle's side feels
    as 10-500 Hz error), the reading through the 400 rad/s low-pass (fewer steps, but lag: worse tracking), and the
    interval estimate, which must beat both at 10-500 Hz and the low-pass at tracking, with less dyno noise."""
    from vvdyno_rt.offline import sim
    from vvdyno_rt.config import load_plant
    from vvdyno_rt.cycles import load_cycle

    pc = load_plant(["config/plant/paper-rig.yaml"], [])
    d = pc.driver
    cyc = load_cycle(d.cycle, d.speed_scale, d.min_speed_mps)
    rd = ["controller.sensors.speed_estimator=reading", "controller.resonance_guard.enabled=false"]
    raw = sim.run(_cfg(*rd), pc, duration_s=40.0, cycle=cyc).metrics
    lp = sim.run(_cfg(*rd, "controller.sensors.speed_filter_rad_s=400"), pc, duration_s=40.0, cycle=cyc).metrics
    itv = sim.run(_cfg(), pc, duration_s=40.0, cycle=cyc).metrics  # noise-aware as shipped: interval, omega_n 220
    assert raw["fault"] == lp["fault"] == itv["fault"] == "NONE"
    hi = "torque_err_true_above_10hz_std_nm"
    assert itv[hi] < 0.6 * raw[hi] and itv[hi] < 0.75 * lp[hi], (itv[hi], raw[hi], lp[hi])
    assert itv["dyno_torque_noise_nm"] < 0.8 * min(raw["dyno_torque_noise_nm"], lp["dyno_torque_noise_nm"])
    assert itv["speed_track_rms_rpm"] < 0.85 * lp["speed_track_rms_rpm"]


def test_after_a_resonance_fallback_the_feedback_sees_the_low_passed_reading():
    """noise-aware's guard trips on a 12 Hz ring in the cell: the feedforward takes the fast path and the feedback's
    speed moves from the interval estimate (whose rigid model lacks the mode) to the reading through the guard's
    400 rad/s low-pass, blended over blend_s; before the trip it is the estimate, within the reading's interval."""
    from vvdyno_rt.control.core import Controller

    cfg = _cfg()
    assert cfg.controller.sensors.speed_estimator == "interval"
    ctl = Controller.from_config(cfg)
    dp = cfg.rig.dp_nominal_pa
    w0 = 50.0
    ctl.reset(w0, 20.0, dp)
    k_lp = 1.0 - math.exp(-cfg.controller.resonance_guard.speed_filter_rad_s * DT)
    lp = w0
    rng = np.random.default_rng(7)
    tripped_at = None
    for k in range(3000):
        w = round((w0 + 0.02 * math.sin(2 * math.pi * 12 * k * DT) + 1e-4 * k) / R) * R
        tq = 20.0 + 3.0 * math.sin(2 * math.pi * 12 * k * DT) + rng.normal(0, 0.3)
        ctl.step(w, tq, dp)
        lp += k_lp * (w - lp)
        if ctl.guard.tripped and tripped_at is None:
            tripped_at = k
        if tripped_at is None:
            assert abs(ctl.w_fb - w) <= 0.5 * R + 1e-12  # the estimate, inside the reading's interval
    assert tripped_at is not None and tripped_at < 1500
    assert ctl.guard.beta == 1.0
    assert ctl.w_fb == pytest.approx(lp, abs=1e-12)  # fully blended: the low-passed reading
