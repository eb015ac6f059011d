"""Issue 11 item 3, a more honest emulator: the plant's optional rig features, each off by default.

  pressure.sensor_rate_hz / sensor_noise_std_psi   the reported dP, sampled (DynoStatus's 100 Hz) and held, noisy
  actuator.slew_rate_max_per_s                     the swashplate's slew-rate limit
  shaft.resonance_hz / resonance_damping_ratio     a torsionally compliant two-mass shaft
"""

import math
import random

import can
import numpy as np
import pytest

from vvdyno_rt.offline import sim
from vvdyno_rt.bus.codec import Codec
from vvdyno_rt.bus.rx import RxState
from vvdyno_rt.bus.config import CanConfig
from vvdyno_rt.config import Config, ConfigError, PlantConfig, load_config, load_plant
from vvdyno_rt.plant.emulator import Emulator
from vvdyno_rt.plant.model import Plant
from vvdyno_rt.plant.shaft import CompliantShaft
from vvdyno_rt.units import PSI_PA

DT = 1e-3
OFF = ["shaft.resonance_hz=null", "shaft.resonance_damping_ratio=0.02", "actuator.slew_rate_max_per_s=null",
       "pressure.sensor_rate_hz=null", "pressure.sensor_noise_std_psi=0"]


def _plant(sets=(), seed=1) -> Plant:
    pc = load_plant([], list(sets))
    pc.seed = seed
    return Plant(pc, Config().vehicle, DT)


def _u_profile(n: int) -> list[float]:
    """A command that moves the swashplate both ways (and so dP through the accumulator)."""
    return [0.6 * math.sin(2 * math.pi * 0.7 * k * DT) + (0.3 if (k // 700) % 2 else -0.3) for k in range(n)]


# ------------------------------------------------------------------------------------------------ default = off
def test_default_sim_equals_features_explicitly_off():
    a = sim.run(Config(), PlantConfig(), duration_s=20.0).samples
    b = sim.run(Config(), load_plant([], OFF), duration_s=20.0).samples
    for c in a:
        assert np.array_equal(a[c], b[c], equal_nan=True), c
    # and the comparison sees a feature: each one on changes the run
    for s in ("shaft.resonance_hz=30", "actuator.slew_rate_max_per_s=1", "pressure.sensor_rate_hz=100"):
        c = sim.run(Config(), load_plant([], [s]), duration_s=20.0).samples
        assert not np.array_equal(a["u"], c["u"]), s


def test_default_plant_reports_exact_dp_and_draws_only_the_cells_noise():
    p = _plant()
    assert p.rng_dp is None and not p.compliant and p.actuator.slew is None
    n = 3000
    for u in _u_profile(n):
        p.step(u)
        assert p.measure()[2] == p.actuator.dp  # the exact dP every step
    ref = random.Random(1)  # the plant's seed: one cell sample at construction and one per step, nothing else
    for _ in range(n + 1):
        ref.gauss(0.0, 0.3)
    assert p.rng.getstate() == ref.getstate()
    # the dP sensor's noise comes from its own stream: the plant's (the cell's) is untouched with it on
    q = _plant(["pressure.sensor_rate_hz=100", "pressure.sensor_noise_std_psi=5"])
    for u in _u_profile(n):
        q.step(u)
    assert q.rng.getstate() == ref.getstate() and q.rng_dp is not None


# ------------------------------------------------------------------------------------------------ dP sensor
def test_dp_sensor_holds_a_sample_every_10_steps_without_noise():
    p = _plant(["pressure.sensor_rate_hz=100"])
    assert p.dp_every == 10
    held = true_at_sample = p.measure()[2]  # the sample at construction
    assert held == p.actuator.dp
    changes = 0
    for k, u in enumerate(_u_profile(5000), start=1):
        p.step(u)
        dp = p.measure()[2]
        if k % 10 == 0:
            assert dp == p.actuator.dp  # a fresh sample of the true dP
            true_at_sample = dp
            changes += dp != held
            held = dp
        else:
            assert dp == held == true_at_sample  # held between samples
    assert changes > 400  # the true dP moves (the accumulator), so the samples do


def test_dp_sensor_noise_has_the_configured_std_and_its_own_stream():
    std_psi = 8.0
    p = _plant(["pressure.sensor_rate_hz=100", f"pressure.sensor_noise_std_psi={std_psi}"])
    q = _plant()  # sensor off
    resid, t_on, t_off = [], [], []
    for k, u in enumerate(_u_profile(40_000), start=1):
        p.step(u)
        q.step(u)
        w, t, dp = p.measure()
        t_on.append(t)
        t_off.append(q.measure()[1])
        if k % 10 == 0:
            resid.append(dp - p.actuator.dp)
        else:
            assert dp == p.dp_meas
    r = np.array(resid) / PSI_PA
    assert len(r) == 4000
    assert abs(np.std(r) / std_psi - 1) < 0.05 and abs(np.mean(r)) < 4 * std_psi / math.sqrt(len(r))
    # the truth does not depend on the reported dP (open loop), and the torque cell's noise is the same sequence
    assert t_on == t_off
    # another seed, another dP noise sequence
    p2 = _plant(["pressure.sensor_rate_hz=100", f"pressure.sensor_noise_std_psi={std_psi}"], seed=2)
    for u in _u_profile(10):
        p2.step(u)
    p3 = _plant(["pressure.sensor_rate_hz=100", f"pressure.sensor_noise_std_psi={std_psi}"])
    for u in _u_profile(10):
        p3.step(u)
    assert p2.dp_meas != p3.dp_meas


def test_sim_controller_reads_the_held_dp():
    r = sim.run(Config(), load_plant([], ["pressure.sensor_rate_hz=100", "pressure.sensor_noise_std_psi=5"]), duration_s=10.0)
    assert r.fault == "NONE"
    dp = r.samples["dp_pa"]
    changed = np.count_nonzero(np.diff(dp) != 0)
    assert 0.095 * len(dp) < changed <= 0.1 * len(dp) + 1  # a new value every 10 ticks (noise: every one differs)
    base = sim.run(Config(), PlantConfig(), duration_s=10.0).samples["dp_pa"]
    assert np.count_nonzero(np.diff(base) != 0) > 0.5 * len(base)  # the exact dP moves (nearly) every tick


def test_the_controllers_dp_filter_keeps_the_dp_sensors_noise_off_the_dyno_torque():
    """sensors.dp_filter_rad_s (3 rad/s, the default): the pressure compensation divides by the dP it reads, so a
    noisy, held dP sensor (5 psi at 100 Hz) modulates the dyno torque; through the low-pass it does not. 40 s of
    UDDS, the default controller: the dyno torque's noise above 10 Hz with the filter is the exact-dP run's."""
    noisy = load_plant([], ["pressure.sensor_rate_hz=100", "pressure.sensor_noise_std_psi=5"])
    on = sim.run(Config(), noisy, duration_s=40.0).metrics
    off = sim.run(load_config([], ["controller.sensors.dp_filter_rad_s=null"]), noisy, duration_s=40.0).metrics
    exact = sim.run(Config(), PlantConfig(), duration_s=40.0).metrics
    assert Config().controller.sensors.dp_filter_rad_s == 3.0
    assert off["dyno_torque_noise_nm"] > 1.1 * exact["dyno_torque_noise_nm"], (off, exact)
    assert on["dyno_torque_noise_nm"] < 1.02 * exact["dyno_torque_noise_nm"], (on, exact)
    assert on["torque_err_true_fullband_std_nm"] < off["torque_err_true_fullband_std_nm"]


def test_the_dp_filter_is_a_first_order_lag_from_the_reset_value():
    from vvdyno_rt.control.core import Controller

    ctl = Controller.from_config(Config())
    dp0 = ctl.params.dp_nominal_pa
    ctl.reset(50.0, 10.0, dp0)
    for _ in range(333):  # 1 / 3 rad/s
        ctl.step(50.0, 10.0, 1.1 * dp0)
    assert ctl._dp == pytest.approx(dp0 * (1.0 + 0.1 * (1.0 - math.exp(-3.0 * 0.333))), rel=1e-6)


def test_emulator_dynostatus_carries_the_held_noisy_dp():
    """The bus emulator's DynoStatus (every 10 steps) carries the plant's reported dP, the same values as the
    offline plant for the same commands (to the DBC's resolution)."""
    ch = "plant-features-dp"
    cfg = Config(can=CanConfig(interface="virtual", channel=ch, rate_check_factor=None))
    sets = ["pressure.sensor_rate_hz=100", "pressure.sensor_noise_std_psi=6"]
    ebus = can.Bus(interface="virtual", channel=ch)
    obs_bus = can.Bus(interface="virtual", channel=ch)
    try:
        emu = Emulator(cfg, load_plant([], sets), ebus, Codec(cfg.can))
        obs = RxState(Codec(cfg.can))
        offline = _plant(sets)
        got, want, true = [], [], []
        emu._publish()  # step 0's DynoStatus: the construction sample
        while (m := obs_bus.recv(0)) is not None:
            obs(m)
        assert obs.dyno_status_seq == 1 and abs(obs.dyno_status.dp_pa - offline.measure()[2]) <= 0.01e5 + 1e-6
        for u in _u_profile(2000):
            emu.plant.step(u)
            offline.step(u)
            emu.steps += 1
            seq = obs.dyno_status_seq
            emu._publish()
            while (m := obs_bus.recv(0)) is not None:
                obs(m)
            if obs.dyno_status_seq != seq:
                assert emu.steps % 10 == 0
                got.append(obs.dyno_status.dp_pa)
                want.append(offline.measure()[2])
                true.append(emu.plant.actuator.dp)
        assert len(got) == 200
        got, want = np.array(got), np.array(want)
        assert np.max(np.abs(got - want)) <= 0.5 * 0.02e5 + 1e-6  # to half of DS_DeltaP's 0.02 bar
        noise = (got - np.array(true)) / PSI_PA
        assert abs(np.std(noise) / 6.0 - 1) < 0.15  # the noise is on the bus, not only in the offline plant
    finally:
        ebus.shutdown()
        obs_bus.shutdown()


# ------------------------------------------------------------------------------------------------ slew limit
def test_swashplate_slew_limit_bounds_dd_dt_and_is_inactive_below_it():
    rate = 2.0
    lim = _plant([f"actuator.slew_rate_max_per_s={rate}"]).actuator
    free = _plant().actuator
    d_lim, d_free = [lim.d], [free.d]
    for _ in range(2000):  # a full step 0 -> 1 held 2 s
        lim.step(1.0, 0.0)
        free.step(1.0, 0.0)
        d_lim.append(lim.d)
        d_free.append(free.d)
    v_lim, v_free = np.diff(d_lim) / DT, np.diff(d_free) / DT
    assert v_free[0] > 5.0  # the 0.18 s lag alone starts at 1/0.18 per s
    assert np.max(np.abs(v_lim)) <= rate * (1 + 1e-12)
    assert np.isclose(v_lim[:200], rate).all()  # limited while the lag asks for more
    assert d_lim[-1] > 0.99  # and it still arrives
    # the lag's own rate below the limit: exactly the unlimited swashplate
    lim2, free2 = _plant(["actuator.slew_rate_max_per_s=50"]).actuator, _plant().actuator
    for u in _u_profile(3000):
        lim2.step(u, 0.0)
        free2.step(u, 0.0)
        assert lim2.d == free2.d


def test_slew_limit_slows_the_closed_loop_torque_response():
    a = sim.run(Config(), PlantConfig(), duration_s=40.0).samples
    b = sim.run(Config(), load_plant([], ["actuator.slew_rate_max_per_s=0.5"]), duration_s=40.0)
    assert b.fault == "NONE"
    # the true dyno torque's fastest change: bounded by the swashplate's, K_max dD/dt (K at the top of the dP band
    # and the larger efficiency; the damping and dP terms are small)
    k_max = 0.83 * 2200 * PSI_PA * 63.34e-6 / (2 * math.pi)
    rate_b = np.max(np.abs(np.diff(b.samples["t_dyno_true_nm"]))) / DT
    assert rate_b <= 0.5 * k_max * 1.02
    assert np.max(np.abs(np.diff(a["t_dyno_true_nm"]))) / DT > 2 * rate_b  # the unlimited rig is much faster


# ------------------------------------------------------------------------------------------------ compliant shaft
def _free_ring(f_hz, zeta, seconds, r0=1.0):
    s = CompliantShaft(0.2436, 0.0064, f_hz, zeta, DT, w0=10.0)
    s.r = r0
    s._sides()
    tq = []
    for _ in range(int(seconds / DT)):
        s.step(0.0, 0.0, DT)
        tq.append(s.torque)
    return s, np.array(tq)


def _crossings(x):
    """Upward zero crossings, linearly interpolated [s]."""
    i = np.nonzero((x[:-1] < 0) & (x[1:] >= 0))[0]
    return (i + x[i] / (x[i] - x[i + 1]) + 1) * DT


@pytest.mark.parametrize("f_hz", [5.0, 12.0, 30.0, 50.0])
def test_compliant_shaft_free_oscillation_frequency_and_decay(f_hz):
    zeta = 0.03
    s, tq = _free_ring(f_hz, zeta, 1.5)
    wn = 2 * math.pi * f_hz
    fd = f_hz * math.sqrt(1 - zeta * zeta)
    zc = _crossings(tq)
    f_meas = (len(zc) - 1) / (zc[-1] - zc[0])
    assert f_meas == pytest.approx(fd, rel=1e-4)
    # decay: the log of the positive peaks against time is a line of slope -zeta wn
    i = np.nonzero((tq[1:-1] > tq[:-2]) & (tq[1:-1] >= tq[2:]) & (tq[1:-1] > 0))[0] + 1
    # a sampled peak is within dt of the true one: refine by the parabola through the three samples
    y0, y1, y2 = tq[i - 1], tq[i], tq[i + 1]
    off = 0.5 * (y0 - y2) / (y0 - 2 * y1 + y2)
    peak = y1 - 0.25 * (y0 - y2) * off
    t_pk = (i + off + 1) * DT
    slope = np.polyfit(t_pk, np.log(peak), 1)[0]
    assert -slope == pytest.approx(zeta * wn, rel=1e-3)
    # the first peak from the initial twist rate r0 = 1: theta = r0/wd e^(-zeta wn t) sin(wd t), whose peaks are
    # sqrt(1 - zeta^2) of the envelope; T = k theta
    env = s.k / (2 * math.pi * fd) * math.exp(-zeta * wn * t_pk[0])
    assert peak[0] == pytest.approx(env * math.sqrt(1 - zeta * zeta), rel=1e-3)


def test_undamped_50hz_mode_keeps_its_energy_and_momentum():
    s, _ = _free_ring(50.0, 0.0, 10.0, r0=2.0)  # 500 periods at 20 steps each
    e0 = 0.5 * s.j_eff * 2.0**2
    assert s.energy() == pytest.approx(e0, rel=1e-9)
    assert s.j_trans * s.w + s.j_dyno * s.w_dyno == pytest.approx(s.j * 10.0, rel=1e-12)


def test_compliant_shaft_matches_a_fine_rk4_of_the_two_mass_ode_and_settles_to_the_rigid_cell():
    j_d, j_t, f, z = 0.2436, 0.0064, 30.0, 0.05
    s = CompliantShaft(j_d, j_t, f, z, DT, w0=5.0)
    rng = np.random.default_rng(3)
    tv_seq = rng.uniform(-50, 80, 400)
    td_seq = rng.uniform(-80, 40, 400)
    x = np.array([5.0, 5.0, 0.0])  # w_t, w_d, theta

    def rhs(x, tv, td):
        ts = s.k * x[2] + s.c * (x[0] - x[1])
        return np.array([(tv - ts) / j_t, (ts + td) / j_d, x[0] - x[1]])

    n_sub = 200
    h = DT / n_sub
    for tv, td in zip(tv_seq, td_seq):
        s.step(tv, td, DT)
        for _ in range(n_sub):
            k1 = rhs(x, tv, td)
            k2 = rhs(x + h / 2 * k1, tv, td)
            k3 = rhs(x + h / 2 * k2, tv, td)
            k4 = rhs(x + h * k3, tv, td)
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        assert s.w == pytest.approx(x[0], abs=1e-9)
        assert s.w_dyno == pytest.approx(x[1], abs=1e-9)
        assert s.theta == pytest.approx(x[2], abs=1e-11)
    # constant torques: the ringing dies and the twist torque is the rigid cell's T_meas (docs/physics.md#sign-conventions)
    tv, td = 40.0, -25.0
    for _ in range(3000):
        s.step(tv, td, DT)
    assert s.torque == pytest.approx(j_d / (j_d + j_t) * tv - j_t / (j_d + j_t) * td, abs=1e-6)
    a = (tv + td) / (j_d + j_t)
    w1, wd1 = s.w, s.w_dyno
    s.step(tv, td, DT)
    assert (s.w - w1) / DT == pytest.approx(a, rel=1e-6) and (s.w_dyno - wd1) / DT == pytest.approx(a, rel=1e-6)


def test_plant_with_compliant_shaft_measures_the_twist_torque_on_the_dyno_side():
    p = _plant(["shaft.resonance_hz=20", "torque_cell.noise_std_nm=0", "torque_cell.resolution_nm=0",
                "torque_cell.speed_resolution_rpm=0", "torque_cell.delay_samples=0"])
    assert p.compliant
    assert p.measure()[1] == pytest.approx(p.shaft.torque)  # settled at start: the static twist
    ring = []
    for u in _u_profile(3000):
        p.step(u)
        w, t, _ = p.measure()
        assert t == p.shaft.torque and w == p.shaft.w_dyno
        ring.append(p.shaft.w - p.shaft.w_dyno)
    assert np.max(np.abs(ring)) > 0  # the two sides do move apart
    assert p.w == p.shaft.w  # the truth speed is the vehicle side's


@pytest.mark.parametrize("f_hz", [12.0, 30.0])
def test_closed_loop_with_compliant_shaft_stays_healthy(f_hz):
    r = sim.run(Config(), load_plant([], [f"shaft.resonance_hz={f_hz}"]), duration_s=30.0)
    m = r.metrics
    assert r.fault == "NONE" and m["fault"] == "NONE"
    assert m["speed_track_rms_rpm"] < 1.0
    assert np.all(np.isfinite(r.samples["u"])) and np.max(np.abs(r.samples["u"])) <= 1.0


# ------------------------------------------------------------------------------------------------ config errors
@pytest.mark.parametrize("item,bound", [
    ("shaft.resonance_hz=4", "5 ≤"), ("shaft.resonance_hz=51", "≤ 50"), ("shaft.resonance_damping_ratio=0.9", "≤ 0.7"),
    ("shaft.resonance_damping_ratio=-0.1", "0 ≤"), ("actuator.slew_rate_max_per_s=0", "0.01 ≤"),
    ("pressure.sensor_rate_hz=0", "1 ≤"), ("pressure.sensor_noise_std_psi=-1", "0 ≤"),
    ("pressure.sensor_noise_std_psi=true", "number"),
])
def test_bad_feature_values_name_the_field(item, bound):
    with pytest.raises(ConfigError) as ei:
        load_plant([], [item], set_prefix="plant.")
    msg = str(ei.value)
    assert f"--set plant.{item}" in msg and item.split("=")[0] in msg and bound in msg, msg


def test_a_limit_cycle_through_a_compliant_shaft_is_a_saturation_fault_offline():
    """The finding behind supervisor.saturation_duty_max: the paper-literal controller on a 12 Hz shaft settles into
    a saturated bang-bang cycle that the continuous-hold rule never sees; through the daemon's tick, offline, the
    duty rule latches SATURATION and the command goes safe -- with the shaft-oscillation fault off. With it on (the
    default) the ring-up is OSCILLATION, earlier: the cell rings beyond 4 N m RMS before U saturates."""
    from vvdyno_rt.config import load

    pc = PlantConfig()
    pc.shaft.resonance_hz = 12.0
    on = sim.run(load(Config, ["config/paper-literal.yaml"], []), pc, duration_s=15.0)
    assert on.fault == "OSCILLATION" and on.metrics["fault_detail"]["rms_nm"] > 4.0
    cfg = load(Config, ["config/paper-literal.yaml"], ["supervisor.oscillation_limit_nm=null",
                                                       "supervisor.unsafe_acknowledge=[oscillation_limit_nm]"])
    r = sim.run(cfg, pc, duration_s=15.0)
    assert r.fault == "SATURATION" and r.metrics["fault_detail"]["reason"] == "duty"
    assert r.metrics["fault_t_s"] < 12.0
    assert on.metrics["fault_t_s"] < r.metrics["fault_t_s"]
    for x in (on, r):
        after = x.samples["t_s"] > x.metrics["fault_t_s"] + 0.01
        assert after.any() and (x.samples["u"][after] == cfg.controller.limits.safe_u).all()
