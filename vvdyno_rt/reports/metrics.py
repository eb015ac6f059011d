"""Run metrics (docs/run-database.md#metrics), computed offline from the samples of a run (numpy/scipy; never in the loop).

speed tracking      w - w_v (RMS / max, rpm)
torque fidelity     T_dyno - T_des, T_des = -(J_veh - J_shaft) dw/dt - T_drag(w)   (eq. 5)
  *_lowpass_*       the paper's method: measured shaft speed, zero-phase derivative, dyno torque from the cell as
                    T_dyno = J_dyno dw/dt - T_meas (meas) or the emulator's true dyno torque (true); both torques
                    through the same zero-phase low-pass (metrics.derivative_cutoff_hz, 10 Hz): blind above it
  torque_err_true_* the emulator's truth, no filter (full band): e = J_veh dw_true/dt + T_drag(w_true) - T_veh_true,
                    the torque the road would have needed for the motion the vehicle's side of the shaft made, minus
                    the torque the vehicle made (rigid shaft: = T_dyno_true + (J_veh - J_shaft) dw_true/dt + T_drag);
                    split into bands by a one-segment periodogram (Parseval: the bands add up in quadrature to the
                    full-band std); its mean is the offset the std hides (it makes the road speed drift).
                    A compliant shaft (the truth's dyno-side speed w_dyno_true differs from w_true): the error at the
                    dyno's flange, e = T_dyno_true + (J_veh - J_shaft) dw_dyno_true/dt + T_drag(w_dyno_true) -- what
                    the dyno stands in for on the road lies beyond its flange (the rest of the vehicle, J_veh - J_trans,
                    and the drag); the twist mode is the driveline's own and rings on the road too. The vehicle side's
                    formula would charge it: J_veh times the twist's acceleration is ~J_veh / J_eff (1350 at 12 Hz on the
                    paper rig) times the shaft torque's ringing, tens of N*m for a ringing the cell barely sees.
                    ``torque_err_true_at`` says which: "vehicle side (rigid shaft)" or "dyno flange (compliant shaft)".
dyno torque noise   std of the true dyno torque above 10 Hz (what the dyno injects into the driveline)
cell oscillation    the supervisor's OSCILLATION statistic over the run (measured): the cell torque above
                    supervisor.oscillation_above_hz, RMS over oscillation_window_s, the highest level it held for
                    oscillation_hold_s without a break -- the fault trips where this exceeds the limit
road fidelity       w against the speed the same (true) T_veh history gives on the road (eq. 4)
driver error        w against the cycle speed (paper: 17 rpm std)
"""

from __future__ import annotations

import math

import numpy as np

from vvdyno_rt.config import Config
from vvdyno_rt.control.vehicle import RoadLoad
from vvdyno_rt.control.vehicle import road_speed as _road_speed
from vvdyno_rt.flags import FLAG_RESONANCE_FALLBACK, SATURATED
from vvdyno_rt.units import MPH_MPS, RPM_RAD_S


def _lowpass(x: np.ndarray, fc: float, fs: float) -> np.ndarray:
    if len(x) < 20:
        return x
    from scipy import signal  # offline only (1 s to import): never in the RT process

    sos = signal.butter(2, fc, fs=fs, output="sos")
    return signal.sosfiltfilt(sos, x)


# frequency bands of the full-band torque error [Hz] (the last one ends at Nyquist: 500 Hz at 1 kHz)
BANDS_HZ: tuple[tuple[float, float], ...] = ((0.0, 1.0), (1.0, 10.0), (10.0, 100.0), (100.0, math.inf))
NOISE_ABOVE_HZ = 10.0


def band_name(lo: float, hi: float, fs: float) -> str:
    return f"{lo:g}-{(fs / 2 if math.isinf(hi) else hi):g}_hz"


def band_std(x: np.ndarray, dt: float, bands=BANDS_HZ) -> list[float]:
    """Std of x (mean removed) in each frequency band [lo, hi) Hz from the one-segment periodogram of the whole
    record (rectangular window: Parseval, so the squares of the bands add up to the variance)."""
    x = np.asarray(x, float)
    n = len(x)
    if n < 2:
        return [math.nan] * len(bands)
    X = np.fft.rfft(x - np.mean(x))
    p = np.abs(X) ** 2
    # one-sided: every bin but DC (and Nyquist for even n) counts twice
    p[1:] *= 2.0
    if n % 2 == 0:
        p[-1] /= 2.0
    p /= n * n
    f = np.fft.rfftfreq(n, dt)
    return [float(math.sqrt(np.sum(p[(f >= lo) & (f < hi)]))) for lo, hi in bands]


def error_psd(x: np.ndarray, dt: float, nperseg: int = 4096) -> tuple[np.ndarray, np.ndarray]:
    """(f [Hz], one-sided PSD [unit^2/Hz]) by Welch (Hann, 50 % overlap): for the report's spectrum figure."""
    from scipy import signal  # offline only

    n = min(nperseg, len(x))
    return signal.welch(np.asarray(x, float), fs=1.0 / dt, nperseg=n)


def cell_oscillation(cfg: Config, t_meas: np.ndarray, dt: float) -> np.ndarray:
    """The supervisor's OSCILLATION statistic (control/ringing.py RingMeter) over a cell torque trace: RMS [N*m]."""
    from scipy import signal  # offline only

    from vvdyno_rt.control.ringing import highpass2
    from vvdyno_rt.runtime.supervisor import OSCILLATION_CLIP

    sv = cfg.supervisor
    x = np.asarray(t_meas, float)
    x = x[np.isfinite(x)]
    if len(x) == 0:
        return x
    b0, b1, b2, a1, a2 = highpass2(sv.oscillation_above_hz, dt)
    zi = np.array([(b1 + b2) * x[0], b2 * x[0]])  # at rest on the first sample, as the supervisor starts
    y, _ = signal.lfilter([b0, b1, b2], [1.0, a1, a2], x, zi=zi)
    if sv.oscillation_limit_nm is not None:
        c = OSCILLATION_CLIP * sv.oscillation_limit_nm
        y = np.clip(y, -c, c)
    k = min(1.0, dt / sv.oscillation_window_s)
    ms, _ = signal.lfilter([k], [1.0, -(1.0 - k)], y * y, zi=[0.0])
    return np.sqrt(ms)


def cell_oscillation_max(cfg: Config, t_meas: np.ndarray, dt: float) -> float | None:
    """The highest RMS (cell_oscillation) held for supervisor.oscillation_hold_s without a break: the
    OSCILLATION fault trips where this exceeds oscillation_limit_nm."""
    r = cell_oscillation(cfg, t_meas, dt)
    if not len(r):
        return None
    n = max(1, int(round(cfg.supervisor.oscillation_hold_s / dt)))
    if n >= len(r):
        return float(r.min())
    from scipy.ndimage import minimum_filter1d

    held = minimum_filter1d(r, n, origin=(n - 1) // 2)  # min over the trailing n samples [k - n + 1, k]
    return float(held[n - 1:].max())


def compliant(s: dict[str, np.ndarray]) -> bool:
    """True when the truth has a dyno-side speed apart from the vehicle side's (a compliant shaft)."""
    wd, w = s.get("w_dyno_true_rad_s"), s.get("w_true_rad_s")
    return (wd is not None and w is not None and len(wd) == len(w) and bool(np.all(np.isfinite(wd)))
            and not np.array_equal(wd, w))


def torque_error_at(s: dict[str, np.ndarray]) -> str:
    return "dyno flange (compliant shaft)" if compliant(s) else "vehicle side (rigid shaft)"


def torque_error_true(cfg: Config, s: dict[str, np.ndarray], dt: float, j_shaft_true: float | None = None) -> np.ndarray:
    """The full-band eq. 5 error from the emulator's truth (no filter), one value per tick but the last:
    e[k] = J_veh (w[k+1] - w[k]) / dt + T_drag(w[k]) - T_veh[k+1]. The plant advances w[k] -> w[k+1] with
    T_veh[k+1] and T_dyno[k] (the samples' order), so for a rigid shaft this is exactly
    T_dyno[k] + (J_veh - J_shaft) dw/dt + T_drag(w[k]).

    A compliant shaft (:func:`compliant`): at the dyno's flange (module doc),
    e[k] = T_dyno[k] + (J_veh - J_shaft) (w_d[k+1] - w_d[k]) / dt + T_drag(w_d[k]), J_shaft the plant's
    J_trans + J_dyno (``j_shaft_true``; without it the controller's rig.j_*). On a rigid shaft the two are one."""
    road = RoadLoad.from_config(cfg.vehicle)
    if compliant(s):
        wd = s["w_dyno_true_rad_s"]
        j_shaft = cfg.rig.j_shaft_kgm2 if j_shaft_true is None else j_shaft_true
        return s["t_dyno_true_nm"][:-1] + (cfg.vehicle.j_veh_kgm2 - j_shaft) * np.diff(wd) / dt + _drag_vec(road, wd[:-1])
    w = s["w_true_rad_s"]
    tv = s["t_veh_true_nm"]
    dw = np.diff(w) / dt
    return cfg.vehicle.j_veh_kgm2 * dw + _drag_vec(road, w[:-1]) - tv[1:]


def _drag_vec(road: RoadLoad, w: np.ndarray) -> np.ndarray:
    return road.torque_array(w)


def torque_desired(cfg: Config, w: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """(T_des of eq. 5, the filtered dw/dt) from a measured speed trace."""
    fs = 1.0 / dt
    wf = _lowpass(w, cfg.metrics.derivative_cutoff_hz, fs)
    dw = np.gradient(wf, dt)
    road = RoadLoad.from_config(cfg.vehicle)
    j_veh, j_shaft = cfg.vehicle.j_veh_kgm2, cfg.rig.j_shaft_kgm2
    return -(j_veh - j_shaft) * dw - _drag_vec(road, wf), dw


def road_speed(cfg: Config, t_veh: np.ndarray, w0: float, dt: float) -> np.ndarray:
    """The same vehicle on the road under the torque history (control/vehicle.py road_speed, uniform step dt)."""
    return _road_speed(RoadLoad.from_config(cfg.vehicle), cfg.vehicle.j_veh_kgm2, t_veh, w0, dt=dt)


def excursions(t: np.ndarray, v: np.ndarray, t_cyc: np.ndarray, v_cyc: np.ndarray, tol_mph: float = 2.0, tol_s: float = 1.0) -> list[dict]:
    """Drive-trace excursions: times where v is outside [min, max] of the cycle over [t - tol_s, t + tol_s] +- tol.

    This is the usual dyno drive-trace tolerance (speed within +-2 mph of the trace within +-1 s)."""
    if len(t) == 0:
        return []
    tol = tol_mph * MPH_MPS
    # the envelope of the cycle over a +-tol_s window, on the run's own time base
    step = max(1, int(round(0.01 / max(t[1] - t[0], 1e-9)))) if len(t) > 1 else 1
    ts = t[::step]
    vs = v[::step]
    cyc = np.interp(ts, t_cyc, v_cyc)
    dts = ts[1] - ts[0] if len(ts) > 1 else 1.0
    n = max(1, int(round(tol_s / dts)))
    from scipy.ndimage import maximum_filter1d, minimum_filter1d

    hi = maximum_filter1d(cyc, 2 * n + 1, mode="nearest") + tol
    lo = minimum_filter1d(cyc, 2 * n + 1, mode="nearest") - tol
    bad = (vs > hi) | (vs < lo)
    out = []
    i = 0
    while i < len(bad):
        if bad[i]:
            j = i
            while j + 1 < len(bad) and bad[j + 1]:
                j += 1
            seg = slice(i, j + 1)
            dev = np.where(vs[seg] > hi[seg], vs[seg] - hi[seg], lo[seg] - vs[seg])
            out.append({"start_s": float(ts[i]), "end_s": float(ts[j]), "max_beyond_mph": float(dev.max() / MPH_MPS)})
            i = j + 1
        else:
            i += 1
    return out


def compute(cfg: Config, s: dict[str, np.ndarray], dt: float, skip_s: float = 1.0,
            j_shaft_true: float | None = None) -> dict:
    """Metrics from a samples dict (columns of the run DB). The first skip_s seconds (start-up) are left out.
    j_shaft_true: the plant's J_trans + J_dyno, for the flange error on a compliant shaft (torque_error_true)."""
    n = len(s["t_s"])
    out: dict = {"steps": int(n)}
    if n < 50:
        return out
    i0 = min(int(skip_s / dt), n // 2)
    # the zero-phase filter's end transient: leave out the last 0.5 s of the filtered torque comparison
    i1 = max(i0 + 1, n - int(0.5 / dt)) if n * dt > 4.0 else n
    w, w_v = s["w_rad_s"], s["w_v_rad_s"]
    fs = 1.0 / dt
    fc = cfg.metrics.derivative_cutoff_hz
    e_track = (w - w_v)[i0:] / RPM_RAD_S
    out["speed_track_rms_rpm"] = float(np.sqrt(np.mean(e_track**2)))
    out["speed_track_max_rpm"] = float(np.max(np.abs(e_track)))
    t_des, dw = torque_desired(cfg, w, dt)
    t_dyno_meas = cfg.rig.j_dyno_kgm2 * dw - _lowpass(s["t_meas_nm"] * cfg.controller.sensors.torque_sign - cfg.controller.sensors.torque_offset_nm, fc, fs)
    e_tq = (t_dyno_meas - t_des)[i0:i1]
    out["torque_err_lowpass_hz"] = fc
    out["torque_err_meas_lowpass_std_nm"] = float(np.std(e_tq))
    out["torque_err_meas_lowpass_max_nm"] = float(np.max(np.abs(e_tq)))
    truth = all(k in s and np.all(np.isfinite(s[k])) for k in ("t_dyno_true_nm", "w_true_rad_s", "t_veh_true_nm"))
    if truth:
        e_lp = (_lowpass(s["t_dyno_true_nm"], fc, fs) - t_des)[i0:i1]
        out["torque_err_true_lowpass_std_nm"] = float(np.std(e_lp))
        out["torque_err_true_lowpass_max_nm"] = float(np.max(np.abs(e_lp)))
        e_true = torque_error_true(cfg, s, dt, j_shaft_true)[i0:]
        out["torque_err_true_at"] = torque_error_at(s)
        out["torque_err_true_fullband_std_nm"] = float(np.std(e_true))
        out["torque_err_true_fullband_max_nm"] = float(np.max(np.abs(e_true)))
        out["torque_err_true_mean_nm"] = float(np.mean(e_true))
        out["torque_err_true_bands_nm"] = {band_name(lo, hi, fs): v for (lo, hi), v in zip(BANDS_HZ, band_std(e_true, dt))}
        lo10, hi10 = band_std(e_true, dt, ((0.0, NOISE_ABOVE_HZ), (NOISE_ABOVE_HZ, math.inf)))
        out["torque_err_true_below_10hz_std_nm"] = lo10
        out["torque_err_true_above_10hz_std_nm"] = hi10
        out["dyno_torque_noise_nm"] = band_std(s["t_dyno_true_nm"][i0:], dt, ((NOISE_ABOVE_HZ, math.inf),))[0]
        w_true = s["w_true_rad_s"]
        w_road = road_speed(cfg, s["t_veh_true_nm"], float(w_true[0]), dt)
        e_road = (w_true - w_road) / RPM_RAD_S
        out["road_fidelity_rms_rpm"] = float(np.sqrt(np.mean(e_road**2)))
        out["road_fidelity_max_rpm"] = float(np.max(np.abs(e_road)))
        t_veh_err = (s["t_veh_hat_nm"] - s["t_veh_true_nm"])[i0:]
        out["observer_err_std_nm"] = float(np.std(t_veh_err))
    else:
        for k in ("torque_err_true_lowpass_std_nm", "torque_err_true_fullband_std_nm", "torque_err_true_mean_nm",
                  "torque_err_true_bands_nm", "dyno_torque_noise_nm", "road_fidelity_rms_rpm", "torque_err_true_at"):
            out[k] = None
    if "v_cycle_mps" in s and np.all(np.isfinite(s["v_cycle_mps"])):
        ratio = cfg.vehicle.ratio_m_per_rad
        e_drv = (w - s["v_cycle_mps"] / ratio)[i0:] / RPM_RAD_S
        out["driver_err_std_rpm"] = float(np.std(e_drv))
    else:
        out["driver_err_std_rpm"] = None
    out["cell_oscillation_max_nm"] = cell_oscillation_max(cfg, s["t_meas_nm"], dt)
    flags = s["flags"].astype(np.int64)
    out["u_saturated_fraction"] = float(np.mean((flags & SATURATED) != 0))
    # the resonance guard (controller.resonance_guard): when it latched its fallback [s into the samples], or None
    fb = np.nonzero(flags & FLAG_RESONANCE_FALLBACK)[0]
    out["resonance_fallback_at_s"] = float(s["t_s"][fb[0]] - s["t_s"][0]) if len(fb) else None
    u_ff, u_fb = s["u_ff"][i0:], s["u_fb"][i0:]
    out["u_ff_rms"] = float(np.sqrt(np.mean(u_ff**2)))
    out["u_fb_rms"] = float(np.sqrt(np.mean(u_fb**2)))
    out["u_noise_above_10hz"] = band_std(s["u"][i0:], dt, ((NOISE_ABOVE_HZ, math.inf),))[0]
    return out


def timing(s: dict[str, np.ndarray]) -> dict:
    """Loop-timing figures from the samples' period_us / compute_us columns (real-time runs)."""
    out: dict = {}
    per = s.get("period_us")
    if per is not None and len(per) and np.any(np.isfinite(per)):
        p = per[np.isfinite(per)]
        out["period_p50_us"] = float(np.percentile(p, 50))
        out["period_p99_us"] = float(np.percentile(p, 99))
        out["period_max_us"] = float(np.max(p))
    cmp_ = s.get("compute_us")
    if cmp_ is not None and len(cmp_) and np.any(np.isfinite(cmp_)):
        c = cmp_[np.isfinite(cmp_)]
        out["compute_p50_us"] = float(np.percentile(c, 50))
        out["compute_p99_us"] = float(np.percentile(c, 99))
    return out


def json_safe(obj):
    """JSON-safe copy: NaN/inf -> None, numpy scalars -> Python numbers, tuples -> lists."""
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj
