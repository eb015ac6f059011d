"""The fidelity metrics (issue 11): the full-band error from the emulator's truth, its bands, its mean, the dyno
torque noise. Each is checked against what it claims to measure, on signals whose answer is known."""

import math

import numpy as np
import pytest

from vvdyno_rt import metrics, sim
from vvdyno_rt.config import Config, PlantConfig
from vvdyno_rt.control.vehicle import RoadLoad


def test_band_std_partitions_the_variance_and_places_a_sine():
    rng = np.random.default_rng(3)
    dt = 1e-3
    t = np.arange(200_000) * dt
    x = 2.0 * np.sin(2 * np.pi * 50.0 * t) + 0.3 * np.sin(2 * np.pi * 0.5 * t) + 0.1 * rng.standard_normal(len(t))
    b = metrics.band_std(x, dt)
    assert sum(v * v for v in b) == pytest.approx(np.var(x), rel=1e-9)  # Parseval: the bands add up
    assert b[2] == pytest.approx(math.sqrt(2.0**2 / 2 + 0.01 * 0.18), rel=0.02)  # 50 Hz sine + its share of the noise
    assert b[0] == pytest.approx(math.sqrt(0.3**2 / 2 + 0.01 * 0.002), rel=0.02)
    assert b[3] == pytest.approx(0.1 * math.sqrt(0.8), rel=0.02)  # white noise: 400 of the 500 Hz


def test_full_band_error_is_eq5_from_the_truth_exactly():
    """For the rigid shaft, J_veh dw/dt + T_drag - T_veh (the metric) equals the issue's
    T_dyno + (J_veh - J_shaft) dw/dt + T_drag, sample by sample, with the plant's own step order."""
    cfg = Config()
    r = sim.run(cfg, PlantConfig(), duration_s=5.0)
    s, dt = r.samples, cfg.loop.dt_s
    run = s["state"] == 2  # the metrics cover the RUNNING ticks (after the supervisor's start-up)
    s = {k: v[run] for k, v in s.items()}
    e = metrics.torque_error_true(cfg, s, dt)
    w = s["w_true_rad_s"]
    dw = np.diff(w) / dt
    road = RoadLoad.from_config(cfg.vehicle)
    drag = np.array([road.torque(x) for x in w[:-1]])
    alt = s["t_dyno_true_nm"][:-1] + (cfg.vehicle.j_veh_kgm2 - cfg.rig.j_shaft_kgm2) * dw + drag
    assert np.max(np.abs(e - alt)) < 1e-6 * max(1.0, np.max(np.abs(e)))
    m = r.metrics
    assert m["torque_err_true_fullband_std_nm"] == pytest.approx(np.std(e[1000:]), rel=1e-9)
    bands = list(m["torque_err_true_bands_nm"].values())
    assert list(m["torque_err_true_bands_nm"]) == ["0-1_hz", "1-10_hz", "10-100_hz", "100-500_hz"]
    assert math.sqrt(sum(v * v for v in bands)) == pytest.approx(m["torque_err_true_fullband_std_nm"], rel=1e-6)
    assert m["torque_err_true_below_10hz_std_nm"] == pytest.approx(math.hypot(bands[0], bands[1]), rel=1e-6)
    assert m["torque_err_true_above_10hz_std_nm"] == pytest.approx(math.hypot(bands[2], bands[3]), rel=1e-6)


def test_cell_offset_shows_in_the_mean_and_noise_in_the_dyno_torque():
    """A 0.5 N m cell offset the controller does not know is a 0.5 N m torque the vehicle does not make: it is
    invisible in the std but not in the mean. More cell noise is more dyno torque above 10 Hz."""
    base = sim.run(Config(), PlantConfig(), duration_s=20.0).metrics
    off = PlantConfig()
    off.torque_cell.offset_nm = 0.5
    m_off = sim.run(Config(), off, duration_s=20.0).metrics
    assert abs(base["torque_err_true_mean_nm"]) < 0.1
    assert abs(m_off["torque_err_true_mean_nm"]) > 0.3
    loud = PlantConfig()
    loud.torque_cell.noise_std_nm = 1.2
    m_loud = sim.run(Config(), loud, duration_s=20.0).metrics
    assert m_loud["dyno_torque_noise_nm"] > 1.5 * base["dyno_torque_noise_nm"]
    assert m_loud["torque_err_true_fullband_std_nm"] > base["torque_err_true_fullband_std_nm"]
