"""Issue 11 item 3: the resonance guard (control/ringing.py, controller.resonance_guard in config/noise-aware.yaml).

The noise-aware layer's slow feedforward filter rings up a compliant shaft's mode at 9-16 Hz into the OSCILLATION
fault; the guard sees the ringing in 8-25 Hz early and falls back to the default's fast feedforward path, which
holds the mode down. It must not trip in normal driving, and until it trips it must change nothing."""

import math

import numpy as np
import pytest
from scipy import signal

from vvdyno_rt.offline import sim
from vvdyno_rt.config import Config, ConfigError, PlantConfig, load, load_config
from vvdyno_rt.control.core import Controller
from vvdyno_rt.control.ringing import BandPass, ResonanceGuard
from vvdyno_rt.flags import FLAG_RESONANCE_FALLBACK

DT = 1e-3
NA = ["config/paper-rig.yaml", "config/noise-aware.yaml"]


def test_the_band_filter_is_a_4th_order_butterworth_high_and_low_pass():
    """The guard's band, tick by tick, is scipy's Butterworth HP(8 Hz) x LP(25 Hz)."""
    x = np.random.default_rng(3).normal(0.0, 1.0, 4000) + 40.0  # an offset: a constant torque is no ringing
    bp = BandPass(8.0, 25.0, DT)
    got = np.array([bp.step(v) for v in x])
    sos = np.vstack([signal.butter(4, 8.0, "highpass", fs=1 / DT, output="sos"),
                     signal.butter(4, 25.0, "lowpass", fs=1 / DT, output="sos")])
    y = signal.sosfilt(sos, x - x[0])
    assert np.max(np.abs(got - y)) < 1e-9
    _, h = signal.sosfreqz(sos, worN=[2.0, 12.0, 100.0], fs=1 / DT)
    assert abs(h[0]) < 0.02 and abs(abs(h[1]) - 1.0) < 0.1 and abs(h[2]) < 0.01  # the band is where the modes are


def _guard(**kw):
    p = dict(band_hz=(8.0, 25.0), amplitude_nm=0.5, lobes=4, growth_min=0.7, blend_s=0.1, dt=DT)
    p.update(kw)
    return ResonanceGuard(**p)


def _trip_time(g, x):
    for k, v in enumerate(x):
        if g.step(v):
            return k * DT
    return None


T = np.arange(0, 3.0, DT)


@pytest.mark.parametrize("name, x", [
    ("a 1000 N m step at once", np.where(T > 0.5, 1000.0, 0.0)),
    ("a 95 N m e-motor tip-in, 10 ms", np.where(T > 0.5, 95.0 * (1.0 - np.exp(-(T - 0.5) / 0.01)), 0.0)),
    ("50 N m steps up and down every 0.4 s", 50.0 * ((T // 0.4) % 2)),
    ("the cell's noise doubled, quantized", np.round(np.random.default_rng(2).normal(20.0, 0.6, len(T)) / 0.05) * 0.05),
    ("a 12 Hz ring of 0.4 N m", 0.4 * np.sin(2 * math.pi * 12 * T)),
    ("a 40 Hz ring of 1 N m (above the band: noise-aware is stable at 30 Hz)", np.sin(2 * math.pi * 40 * T)),
])
@pytest.mark.parametrize("band, lobes", [((8.0, 25.0), 4), ((4.0, 25.0), 10)], ids=["8-25Hz/4", "4-25Hz/10 (noise-aware)"])
def test_the_guard_does_not_trip_on_steps_noise_or_small_rings(name, x, band, lobes):
    """A step rings the band filter as well, but its lobes die by 0.27-0.44 per lobe after the second: at most two
    in a row, whatever its size (the RMS statistic of the supervisor cannot tell it from a ringing)."""
    assert _trip_time(_guard(band_hz=band, lobes=lobes), x) is None, name


@pytest.mark.parametrize("name, x, t_max", [
    ("a 5 Hz ring of 1 N m", 30.0 + np.sin(2 * math.pi * 5 * T), 1.3),
    ("a 5 Hz ring-up from 0.1 N m in the cell's noise (x e per 0.5 s)", 30.0 + 0.1 * np.exp(T * 2.0)
     * np.sin(2 * math.pi * 5 * T) + np.random.default_rng(6).normal(0, 0.3, len(T)), 2.2),
    ("a 12 Hz ring of 0.6 N m", 30.0 + 0.6 * np.sin(2 * math.pi * 12 * T), 0.6),
])
def test_the_noise_aware_setting_sees_a_5_hz_ring_in_time(name, x, t_max):
    """noise-aware's guard (4-25 Hz, 10 half-cycles: the interval speed estimator's rigid model lacks a 5 Hz mode,
    which at omega_n 220 rings up slowly): a 5 Hz ring trips it after 10 lobes, about a second."""
    g = _guard(band_hz=(4.0, 25.0), lobes=10)
    tt = _trip_time(g, x)
    assert tt is not None and tt < t_max and g.trip_amplitude_nm >= 0.5, (name, tt)


@pytest.mark.parametrize("name, x, t_max", [
    ("a 12 Hz ring of 0.6 N m", 30.0 + 0.6 * np.sin(2 * math.pi * 12 * T), 0.3),
    ("the same in the cell's noise", 30.0 + 0.6 * np.sin(2 * math.pi * 12 * T)
     + np.random.default_rng(4).normal(0, 0.3, len(T)), 0.3),
    ("a 12 Hz ring-up from 0.05 N m (x e per 0.29 s)", 0.05 * np.exp(T * 3.5) * np.sin(2 * math.pi * 12 * T), 0.95),
    ("a 9 Hz ring of 1 N m", np.sin(2 * math.pi * 9 * T), 0.4),
])
def test_the_guard_trips_on_a_ring_that_holds_or_grows(name, x, t_max):
    g = _guard()
    tt = _trip_time(g, x)
    assert tt is not None and tt < t_max and g.tripped and g.trip_amplitude_nm >= 0.5, (name, tt)


def test_a_tripped_guard_blends_in_and_stays_latched_through_a_reset():
    g = _guard(blend_s=0.1)
    k = _trip_time(g, np.sin(2 * math.pi * 12 * T))
    assert k is not None and g.beta == pytest.approx(DT / 0.1)
    betas = [g.beta] + [(g.step(0.0), g.beta)[1] for _ in range(120)]
    assert np.all(np.diff(betas) >= 0) and betas[-1] == 1.0
    assert betas[49] == pytest.approx(0.5, abs=0.011)
    g.reset()
    assert g.tripped and g.beta == 1.0 and not g.step(0.0)  # the driveline did not change between two runs


def test_an_untripped_guard_changes_nothing():
    """The same inputs through the noise-aware controller with and without the guard: bit-identical commands
    while the guard has not tripped (a torque history with a 30 N m tip-in, noise and a ramp, no ringing)."""
    cfg_on = load_config(NA)
    cfg_off = load_config(NA, ["controller.resonance_guard.enabled=false"])
    a, b = Controller.from_config(cfg_on), Controller.from_config(cfg_off)
    assert a.guard is not None and b.guard is None
    rng = np.random.default_rng(5)
    dp = cfg_on.rig.dp_nominal_pa
    for c in (a, b):
        c.reset(10.0, 5.0, dp)
    w = 10.0
    for k in range(6000):
        tq = 5.0 + 30.0 * (1.0 - math.exp(-max(0, k - 2000) * DT / 0.5)) + 0.01 * max(0, k - 4000) + rng.normal(0, 0.3)
        sa, sb = a.step(w, tq, dp), b.step(w, tq, dp)
        assert sa == sb, (k, sa, sb)
        w += 0.001 * (sa.w_v - w) * 50
    assert not a.guard.tripped


@pytest.mark.parametrize("sets", [[], ["controller.feedforward.inversion=tustin"]], ids=["model", "tustin"])
def test_noise_aware_on_a_compliant_shaft_falls_back_instead_of_faulting(sets):
    """Without the guard the noise-aware layer rings a 12 Hz shaft up into OSCILLATION within 2 s; with it the
    guard trips within a second, the event says so, and the run goes on without a fault and without ringing
    beyond the fault's limit."""
    pc = PlantConfig()
    pc.shaft.resonance_hz = 12.0
    off = sim.run(load(Config, NA, sets + ["controller.resonance_guard.enabled=false"]), pc, duration_s=6.0)
    assert off.fault == "OSCILLATION" and off.metrics["fault_t_s"] < 3.0
    on = sim.run(load(Config, NA, sets), pc, duration_s=6.0)  # tustin: a second eq. 16 filter at lambda 300
    assert on.fault == "NONE", on.metrics.get("fault_detail")
    assert on.metrics["resonance_fallback_at_s"] is not None and on.metrics["resonance_fallback_at_s"] < 1.5
    ev = [e for e in on.events if e[2] == "resonance_fallback"]
    assert len(ev) == 1 and ev[0][3]["amplitude_nm"] >= 0.5 and ev[0][3]["band_hz"] == [4.0, 25.0]
    fl = on.samples["flags"].astype(int)
    first = int(np.argmax((fl & FLAG_RESONANCE_FALLBACK) != 0))
    assert ((fl[first:] & FLAG_RESONANCE_FALLBACK) != 0).all()  # latched
    assert on.metrics["cell_oscillation_max_nm"] < 4.0
    # after the fallback the mode is held down: the last 2 s of the band's torque peak below the trip's lobe
    bp = BandPass(4.0, 25.0, DT)
    y = np.array([bp.step(v) for v in on.samples["t_meas_nm"]])
    assert np.abs(y[-2000:]).max() < ev[0][3]["amplitude_nm"], (np.abs(y[-2000:]).max(), ev[0][3])


def test_noise_aware_on_a_rigid_shaft_never_falls_back():
    """US06's hardest minute (its tip-in at 48.8 s holds a 5 Hz high-pass's 50 ms RMS at 2.4 N m): no trip."""
    r = sim.run(load(Config, NA, []), _plant_cycle("us06"), duration_s=60.0)
    assert r.fault == "NONE" and r.metrics["resonance_fallback_at_s"] is None
    assert r.metrics["cell_oscillation_max_nm"] is not None


def _plant_cycle(cycle):
    pc = PlantConfig()
    pc.driver.cycle = cycle
    return pc


@pytest.mark.parametrize("sets, words", [
    (["controller.resonance_guard.amplitude_nm=5"], ["resonance_guard.amplitude_nm", "oscillation_limit_nm", "before the fault"]),
    (["controller.resonance_guard.lobes=2"], ["resonance_guard.lobes", "3"]),
    (["controller.resonance_guard.lobes=true"], ["resonance_guard.lobes"]),
    (["controller.resonance_guard.band_hz=[25, 8]"], ["band_hz", "low below high"]),
    (["controller.resonance_guard.band_hz=[8, 250]", "loop.rate_hz=500"], ["band_hz", "0.4 x loop.rate_hz"]),
])
def test_a_bad_guard_setting_names_the_field(sets, words):
    with pytest.raises(ConfigError) as ei:
        load_config(NA, sets)
    msg = str(ei.value)
    assert all(w in msg for w in words), msg


def test_the_default_controller_has_no_guard():
    assert Config().controller.resonance_guard.enabled is False
    assert Controller.from_config(load_config(["config/paper-rig.yaml"])).guard is None


def test_design_says_what_the_guard_does(capsys):
    from vvdyno_rt.cli import main

    assert main(["design", "-c", "config/paper-rig.yaml", "-c", "config/noise-aware.yaml"]) == 0
    out = capsys.readouterr().out
    line = next(x for x in out.splitlines() if x.startswith("resonance"))
    assert "10 half-cycles" in line and "4-25 Hz" in line and "0.5 N·m" in line and "lambda 300" in line, line
    assert main(["design", "-c", "config/paper-rig.yaml"]) == 0
    assert not any(x.startswith("resonance") for x in capsys.readouterr().out.splitlines())  # off: not a word

