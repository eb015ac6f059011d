"""Run metrics (DESIGN §8), computed offline from the samples of a run (numpy/scipy; never in the loop).

speed tracking      w - w_v (RMS / max, rpm)
torque fidelity     T_dyno - T_des, T_des = -(J_veh - J_shaft) dw/dt - T_drag(w)   (eq. 5, paper's method:
                    measured shaft speed, zero-phase derivative; dyno torque from the torque cell as
                    T_dyno = J_dyno dw/dt - T_meas; the "true" variant uses the emulator's dyno torque)
road fidelity       w against the speed the same (true) T_veh history gives on the road (eq. 4)
driver error        w against the cycle speed (paper: 17 rpm std)
Both torques are compared through the same zero-phase low-pass (metrics.derivative_cutoff_hz).
"""

from __future__ import annotations

import math

import numpy as np

from .config import Config
from .control.vehicle import RoadLoad
from .control.vehicle import road_speed as _road_speed
from .flags import SATURATED
from .units import MPH_MPS, RPM_RAD_S


def _lowpass(x: np.ndarray, fc: float, fs: float) -> np.ndarray:
    if len(x) < 20:
        return x
    from scipy import signal  # offline only (1 s to import): never in the RT process

    sos = signal.butter(2, fc, fs=fs, output="sos")
    return signal.sosfiltfilt(sos, x)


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


def compute(cfg: Config, s: dict[str, np.ndarray], dt: float, skip_s: float = 1.0) -> dict:
    """Metrics from a samples dict (columns of the run DB). The first skip_s seconds (start-up) are left out."""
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
    out["torque_err_std_nm"] = float(np.std(e_tq))
    out["torque_err_max_nm"] = float(np.max(np.abs(e_tq)))
    truth = "t_dyno_true_nm" in s and np.all(np.isfinite(s["t_dyno_true_nm"]))
    if truth:
        e_true = (_lowpass(s["t_dyno_true_nm"], fc, fs) - t_des)[i0:i1]
        out["torque_err_true_std_nm"] = float(np.std(e_true))
        out["torque_err_true_max_nm"] = float(np.max(np.abs(e_true)))
        w_true = s["w_true_rad_s"]
        w_road = road_speed(cfg, s["t_veh_true_nm"], float(w_true[0]), dt)
        e_road = (w_true - w_road) / RPM_RAD_S
        out["road_fidelity_rms_rpm"] = float(np.sqrt(np.mean(e_road**2)))
        out["road_fidelity_max_rpm"] = float(np.max(np.abs(e_road)))
        t_veh_err = (s["t_veh_hat_nm"] - s["t_veh_true_nm"])[i0:]
        out["observer_err_std_nm"] = float(np.std(t_veh_err))
    else:
        out["torque_err_true_std_nm"] = None
        out["road_fidelity_rms_rpm"] = None
    if "v_cycle_mps" in s and np.all(np.isfinite(s["v_cycle_mps"])):
        ratio = cfg.vehicle.ratio_m_per_rad
        e_drv = (w - s["v_cycle_mps"] / ratio)[i0:] / RPM_RAD_S
        out["driver_err_std_rpm"] = float(np.std(e_drv))
    else:
        out["driver_err_std_rpm"] = None
    flags = s["flags"].astype(np.int64)
    out["u_saturated_fraction"] = float(np.mean((flags & SATURATED) != 0))
    u_ff, u_fb = s["u_ff"][i0:], s["u_fb"][i0:]
    out["u_ff_rms"] = float(np.sqrt(np.mean(u_ff**2)))
    out["u_fb_rms"] = float(np.sqrt(np.mean(u_fb**2)))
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
