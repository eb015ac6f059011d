"""The fidelity metrics (docs/controller.md#noise-aware-layer): the full-band error from the emulator's truth, its bands, its mean, the dyno
torque noise. Each is checked against what it claims to measure, on signals whose answer is known."""

import math

import numpy as np
import pytest

from vvdyno_rt.reports import metrics

from vvdyno_rt.offline import sim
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


def _road_twin(resonance_hz: float, n: int = 20_000, dt: float = 1e-3):
    """A compliant driveline whose far end IS the road: the 'dyno' side's inertia is the rest of the vehicle
    (J_veh - J_trans) and its torque the drag at the start of each step; the vehicle makes a torque with steps
    (tip-ins) that ring the twist mode. A perfect emulation, by construction."""
    from vvdyno_rt.plant.shaft import CompliantShaft

    cfg = Config()
    j_veh, j_trans = cfg.vehicle.j_veh_kgm2, cfg.rig.j_trans_kgm2
    road = RoadLoad.from_config(cfg.vehicle)
    sh = CompliantShaft(j_veh - j_trans, j_trans, resonance_hz, 0.02, dt, w0=50.0)
    cols: dict[str, list[float]] = {c: [] for c in ("w_true_rad_s", "w_dyno_true_rad_s", "t_veh_true_nm", "t_dyno_true_nm")}
    t_veh, t_far = 0.0, -road.torque(sh.w_dyno)
    for k in range(n):
        cols["w_true_rad_s"].append(sh.w)
        cols["w_dyno_true_rad_s"].append(sh.w_dyno)
        cols["t_veh_true_nm"].append(t_veh)
        cols["t_dyno_true_nm"].append(t_far)
        t_veh = 40.0 if (k // 3000) % 2 else 5.0  # the samples' order: T_veh[k+1] and T_dyno[k] move w[k] -> w[k+1]
        sh.step(t_veh, t_far, dt)
        t_far = -road.torque(sh.w_dyno)
    return cfg, {c: np.array(v) for c, v in cols.items()}, sh.j_dyno + sh.j_trans


@pytest.mark.parametrize("f_hz", [12.0, 30.0])
def test_compliant_shaft_error_is_taken_at_the_dyno_flange(f_hz):
    """On a compliant shaft the error is the dyno flange's: a driveline whose far end is the road itself has none
    (every sample, while its twist rings after each tip-in), where the vehicle side's formula charges J_veh times
    the twist's acceleration -- the driveline's own mode, which rings on the road too."""
    cfg, s, j_shaft = _road_twin(f_hz)
    dt = 1e-3
    assert metrics.compliant(s) and metrics.torque_error_at(s) == "dyno flange (compliant shaft)"
    e = metrics.torque_error_true(cfg, s, dt, j_shaft)
    assert np.max(np.abs(e)) < 1e-6
    # the mode did ring: the two ends' speeds differ, and the vehicle side's formula sees it as a large error
    ring = s["w_true_rad_s"] - s["w_dyno_true_rad_s"]
    assert np.max(np.abs(ring)) > 1e-3
    rigid_formula = metrics.torque_error_true(cfg, {k: v for k, v in s.items() if k != "w_dyno_true_rad_s"}, dt)
    assert np.std(rigid_formula) > 1.0


def test_rigid_shaft_error_unchanged_by_the_dyno_side_column():
    """The rigid plant's truth has w_dyno_true = w_true: the vehicle side's formula, bit for bit as without it."""
    cfg = Config()
    r = sim.run(cfg, PlantConfig(), duration_s=3.0)
    s = r.samples
    assert np.array_equal(s["w_dyno_true_rad_s"], s["w_true_rad_s"]) and not metrics.compliant(s)
    e = metrics.torque_error_true(cfg, s, cfg.loop.dt_s)
    e0 = metrics.torque_error_true(cfg, {k: v for k, v in s.items() if k != "w_dyno_true_rad_s"}, cfg.loop.dt_s)
    assert np.array_equal(e, e0)
    assert r.metrics["torque_err_true_at"] == "vehicle side (rigid shaft)"


def test_compliant_plant_metrics_say_flange_and_stay_near_the_rigid_error():
    """The sim on a 30 Hz shaft (default controller, stable there): the flange error is of the rigid run's size,
    not the mode's ringing times J_veh / J_eff."""
    plant = PlantConfig()
    plant.shaft.resonance_hz = 30.0
    r = sim.run(Config(), plant, duration_s=20.0)
    rig = sim.run(Config(), PlantConfig(), duration_s=20.0).metrics
    m = r.metrics
    assert m["fault"] == "NONE" and m["torque_err_true_at"] == "dyno flange (compliant shaft)"
    assert m["torque_err_true_fullband_std_nm"] < 1.5 * rig["torque_err_true_fullband_std_nm"]
