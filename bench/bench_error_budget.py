"""Where the eq. 5 error comes from (docs/controller.md#noise-aware-layer): the truth-based error of one sim run split three ways.

    python bench/bench_error_budget.py [-c LAYER.yaml ...] [--duration S] [--set k=v ...] [--plant-set k=v ...]

1. estimate vs tracking: e = J_veh dw/dt + T_drag(w) - T_veh (truth, no filter) is the sum of
   the torque estimate's error (T_hat - T_veh: what the virtual vehicle was given) and the tracking part
   (J_veh (dw/dt - dw_v/dt) + the drag difference: the shaft not following the virtual vehicle);
2. by band (0-1, 1-10, 10-100, 100-500 Hz, and below / above 10 Hz), each part;
3. in time: the share of the error energy below / above 10 Hz carried by the worst 1 %, 5 % and 20 % of the
   samples, and the eight worst 1 s windows with what the vehicle did there (speed, torque range, torque rate).
Layers default to config/noise-aware.yaml on config/paper-rig.yaml. Per noise source: run again with
--plant-set torque_cell.noise_std_nm=0 (and resolution_nm=0, speed_resolution_rpm=0). Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from scipy import signal

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from vvdyno_rt.reports import metrics  # noqa: E402

from vvdyno_rt.offline import sim
from vvdyno_rt.config import load_config, load_plant  # noqa: E402
from vvdyno_rt.cycles import load_cycle  # noqa: E402

BANDS = ((0.0, 1.0), (1.0, 10.0), (10.0, 100.0), (100.0, np.inf), (0.0, 10.0), (10.0, np.inf))
NAMES = ("0-1", "1-10", "10-100", "100-500", "0-10", "10-500")


def bands(x: np.ndarray, dt: float) -> dict:
    return {n: round(v, 4) for n, v in zip(NAMES, metrics.band_std(x, dt, BANDS))}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("-c", "--config", action="append", default=None, help="layers on config/paper-rig.yaml")
    ap.add_argument("--duration", type=float, default=300.0, help="seconds of the plant's cycle (0: all of it)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--plant-set", action="append", default=[])
    a = ap.parse_args()
    layers = a.config if a.config is not None else [str(ROOT / "config/noise-aware.yaml")]
    cfg = load_config([ROOT / "config/paper-rig.yaml", *layers], a.set)
    pc = load_plant([ROOT / "config/plant/paper-rig.yaml"], a.plant_set)
    pc.seed = a.seed
    d = pc.driver
    r = sim.run(cfg, pc, duration_s=a.duration or None, cycle=load_cycle(d.cycle, d.speed_scale, d.min_speed_mps))
    s, dt = r.samples, cfg.loop.dt_s
    i0 = int(1.0 / dt)
    e = metrics.torque_error_true(cfg, s, dt, pc.shaft.j_shaft_kgm2)[i0:]
    est = (s["t_veh_hat_nm"][1:] - s["t_veh_true_nm"][1:])[i0:]
    out: dict = {"layers": [str(x) for x in layers], "set": a.set, "plant_set": a.plant_set, "duration_s": a.duration,
                 "error_nm": bands(e, dt), "estimate_part_nm": bands(est, dt), "tracking_part_nm": bands(e - est, dt)}
    sos = signal.butter(6, 10.0, fs=1.0 / dt, output="sos")
    lo = signal.sosfiltfilt(sos, e)
    hi = e - lo
    share = {}
    for name, x in (("below_10hz", lo), ("above_10hz", hi)):
        en = np.sort(x**2)[::-1]
        c = np.cumsum(en) / en.sum()
        share[name] = {f"worst_{int(q * 100)}pct": round(float(c[int(len(c) * q)]), 3) for q in (0.01, 0.05, 0.2)}
    out["energy_share_of_worst_samples"] = share
    t = s["t_s"][1 + i0:]
    w = s["w_true_rad_s"][1 + i0:]
    tv = s["t_veh_true_nm"][1 + i0:]
    win = int(1.0 / dt)
    n = len(lo) // win
    el = (lo[:n * win] ** 2).reshape(n, win).mean(1)
    eh = (hi[:n * win] ** 2).reshape(n, win).mean(1)
    worst = []
    for i in np.argsort(el)[::-1][:8]:
        sl = slice(i * win, (i + 1) * win)
        worst.append({"t_s": round(float(t[i * win]), 1), "below_10hz_rms_nm": round(float(np.sqrt(el[i])), 3),
                      "above_10hz_rms_nm": round(float(np.sqrt(eh[i])), 3),
                      "rpm": round(float(w[sl].mean() * 60 / (2 * np.pi))),
                      "t_veh_range_nm": [round(float(tv[sl].min()), 1), round(float(tv[sl].max()), 1)],
                      "t_veh_rate_max_nm_s": round(float(np.abs(np.diff(tv[sl])).max() / dt))})
    out["worst_1s_windows_below_10hz"] = worst
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
