"""The noise-aware observer (docs/controller.md#noise-aware-layer): a steady-state Kalman filter designed from the stated noise model."""

import math

import numpy as np
import pytest

from vvdyno_rt.config import Config, load_config
from vvdyno_rt.control.core import Controller
from vvdyno_rt.control.design import noise_gains
from vvdyno_rt.control.from_config import design as synthesize
from vvdyno_rt.control.from_config import observer as observer_params
from vvdyno_rt.control.kalman import KalmanObserver, NoiseModel, build_observer, design
from pathlib import Path

from vvdyno_rt.units import RPM_RAD_S

ROOT = Path(__file__).resolve().parents[1]


def noise_aware(*sets):
    return load_config([ROOT / "config/paper-rig.yaml", ROOT / "config/noise-aware.yaml"], list(sets))

DT = 1e-3
J = 0.0064


def model(noise=0.3, walk=17.0):
    return NoiseModel(noise, 0.05, 0.0, 0.1 * RPM_RAD_S, 10.0, walk)


def test_kalman_gain_solves_the_riccati_equation_and_is_stable():
    from vvdyno_rt.control.kalman import discretize, model_matrices

    m = model()
    d = design(J, m, DT)
    A, Bu, G = model_matrices(J, m)
    Ad, Bd, Qd = discretize(A, Bu, G, m.demand_walk_nm_per_sqrt_s**2, DT)
    Qd = Qd + Bd @ Bd.T * m.torque_var
    C = np.array([[1.0, 0.0, 0.0]])
    R = m.speed_var
    P = d.p
    # the a-priori DARE: P = A P A' - A P C' (C P C' + R)^-1 C P A' + Q
    rhs = Ad @ P @ Ad.T - Ad @ P @ C.T @ C @ P @ Ad.T / (C @ P @ C.T + R) + Qd
    assert np.allclose(P, rhs, rtol=1e-6, atol=1e-12)
    assert np.all(np.abs(d.poles) < 1.0)


def test_tracks_a_ramp_without_lag_and_passes_dc_exactly():
    """Static: T_hat = T_meas + J dw/dt. A torque ramp at constant speed is tracked without a steady lag (the rate state)."""
    obs = KalmanObserver(J, model(), DT)
    obs.reset(10.0, 0.0)
    for k in range(3000):
        t = 20.0 * k * DT  # 20 N m/s
        obs.step(t, 10.0)
    assert obs.t_hat == pytest.approx(20.0 * 2999 * DT, abs=0.02)
    # the model damps the rate at the powertrain bandwidth, so the ramp is held by innovations: rate within 15 %
    assert obs.t_rate == pytest.approx(20.0, rel=0.15)


def test_more_noise_or_a_smoother_torque_means_a_slower_filter():
    fast = design(J, model(noise=0.3), DT).poles_rad_s()
    noisy = design(J, model(noise=1.2), DT).poles_rad_s()
    smooth = design(J, model(walk=1.0), DT).poles_rad_s()
    bw = lambda p: sorted(p)[0]  # the torque pair (the speed pole is far faster)
    assert bw(noisy) < 0.8 * bw(fast)
    assert bw(smooth) < 0.5 * bw(fast)


def test_feedforward_filter_passes_less_cell_noise_than_the_eq14_observer():
    """White cell noise only: the std of the feedforward's estimate is far below eq. 14's at 500 rad/s."""
    rng = np.random.default_rng(1)
    n = rng.normal(0.0, 0.3, 20000)
    cfg = noise_aware()
    ours = build_observer(observer_params(cfg))
    lit = build_observer(observer_params(Config()))
    for o in (ours, lit):
        o.reset(10.0, 0.0)
    a, b, v = [], [], []
    for x in n:
        ours.step(float(x), 10.0)
        lit.step(float(x), 10.0)
        a.append(ours.t_ff)
        v.append(ours.t_hat)
        b.append(lit.t_ff)
    assert np.std(a[1000:]) < 0.3 * np.std(b[1000:])
    assert np.std(v[1000:]) < np.std(b[1000:])  # the virtual vehicle's filter is quieter than eq. 14 too


def test_the_gate_meets_a_step_without_the_slow_filters_lag():
    cfg = noise_aware()
    on = build_observer(observer_params(cfg))
    off = build_observer(observer_params(noise_aware("controller.observer.ff_gate_nm=null")))
    for o in (on, off):
        o.reset(10.0, 0.0)
    for k in range(60):
        on.step(25.0, 10.0)
        off.step(25.0, 10.0)
    assert on.t_ff > 20.0 and off.t_ff < on.t_ff - 3.0


def test_noise_gain_is_lower_for_ours_and_grows_with_the_configured_noise():
    cfg = noise_aware()
    ours = noise_gains(cfg, synthesize(cfg), build_observer(observer_params(cfg)))
    loud_cfg = noise_aware("controller.sensors.torque_noise_std_nm=0.6")
    loud = noise_gains(loud_cfg, synthesize(loud_cfg), build_observer(observer_params(loud_cfg)))
    assert loud["torque_cell_to_dyno_torque_nm"] > 1.2 * ours["torque_cell_to_dyno_torque_nm"]
    old_cfg = Config()
    old = noise_gains(old_cfg, synthesize(old_cfg), build_observer(observer_params(old_cfg)))
    assert old["torque_cell_to_dyno_torque_nm"] > 8 * ours["torque_cell_to_dyno_torque_nm"]
    # noise-aware's interval speed estimator is nonlinear: design takes the raw reading, an upper bound on its
    # encoder path, and says so (measured in closed loop: tests/test_interval_speed.py, bench/bench_fidelity.py)
    assert ours["encoder_path"].startswith("raw reading: an upper bound") and old["encoder_path"] == "reading"
    assert old["dyno_torque_noise_nm"] > 2.5 * ours["dyno_torque_noise_nm"]
    # the same layer with its speed low-pass and omega_n 130 (noise-aware before the estimator): linear, 5x lower
    lp = noise_aware("controller.sensors.speed_estimator=reading", "controller.sensors.speed_filter_rad_s=400",
                     "controller.feedback.omega_n_rad_s=130")
    lp_g = noise_gains(lp, synthesize(lp), build_observer(observer_params(lp)))
    assert lp_g["encoder_path"] == "reading, low-passed" and old["dyno_torque_noise_nm"] > 5 * lp_g["dyno_torque_noise_nm"]


def test_controller_stays_pure_and_deterministic():
    a, b = Controller.from_config(noise_aware()), Controller.from_config(noise_aware())
    for c in (a, b):
        c.reset(10.0, 5.0, 1.45e7)
    ua = [a.step(10.0 + 0.001 * k, 5.0 + math.sin(k / 50), 1.45e7).u for k in range(500)]
    ub = [b.step(10.0 + 0.001 * k, 5.0 + math.sin(k / 50), 1.45e7).u for k in range(500)]
    assert ua == ub and all(math.isfinite(u) for u in ua)


def test_noise_aware_layer_on_a_cycle_segment_beats_the_default_over_the_full_band():
    """60 s of UDDS x 0.65: the layer's full-band error and dyno torque noise against today's default's."""
    from vvdyno_rt.offline import sim
    from vvdyno_rt.config import PlantConfig

    base = sim.run(Config(), PlantConfig(), duration_s=60.0).metrics
    ours = sim.run(noise_aware(), PlantConfig(), duration_s=60.0).metrics
    assert ours["torque_err_true_fullband_std_nm"] < 0.6 * base["torque_err_true_fullband_std_nm"]
    assert ours["torque_err_true_above_10hz_std_nm"] < 0.4 * base["torque_err_true_above_10hz_std_nm"]
    # U above 10 Hz (on 60 s the dyno torque above 10 Hz is dominated by the start-up's torque step, for both)
    assert ours["u_noise_above_10hz"] < 0.3 * base["u_noise_above_10hz"]
