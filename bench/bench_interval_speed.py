"""Issue 11: the interval speed estimator (control/interval_speed.py, sensors.speed_estimator: interval) on the emulator.

noise-aware (config/noise-aware.yaml) ships with it: the feedback's speed is the shaft's physics (J_shaft dw/dt =
T_veh + K x dP/dP_nom - b w + bias, x a model of the swashplate driven by the command sent, T_veh the feedforward's
Kalman estimate) held within +-r/2 of the encoder's rounded reading, the clamp teaching the bias, a pull to the
reading. It replaces the 400 rad/s low-pass whose phase capped the feedback at omega_n 130 rad/s; at 220 the
0-10 Hz error falls below 0.8 N m with 10-500 Hz below paper-literal's (docs/measurements.md). The loop is nonlinear, so this bench is
how it is measured: pass --plant-set / --set to move the rig away from the model (K, delay, compliant shafts, noise,
cycles) and compare with --plain (the reading through the 400 rad/s low-pass at omega_n 130: noise-aware before).

    python bench/bench_interval_speed.py [--duration S] [--seed N] [--set k=v ...] [--plant-set k=v ...] [--plain]
                                         [--pull-rad-s X] [--bias-gain X]

Prints one JSON object: the full-band error, 0-10 / 10-500 Hz, the four bands, speed RMS, dyno torque noise, fault
and the resonance guard's fallback time, the share of ticks the interval corrected and the learned bias, for
noise-aware, full UDDS x 0.65, seed 1 unless told.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from vvdyno_rt.offline import sim  # noqa: E402
from vvdyno_rt.config import load_config, load_plant  # noqa: E402
from vvdyno_rt.cycles import load_cycle  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=None, help="seconds (default: the whole cycle)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--set", action="append", default=[], help="controller override (dotted.path=value)")
    ap.add_argument("--plant-set", action="append", default=[], help="emulator override (dotted.path=value)")
    ap.add_argument("--pull-rad-s", type=float, default=None, help="sensors.interval_pull_rad_s (default: the config's)")
    ap.add_argument("--bias-gain", type=float, default=None, help="sensors.interval_bias_gain (default: the config's)")
    ap.add_argument("--plain", action="store_true", help="noise-aware before the estimator (the low-passed reading, omega_n 130)")
    a = ap.parse_args()
    est = (["controller.sensors.speed_estimator=reading", "controller.sensors.speed_filter_rad_s=400",
            "controller.feedback.omega_n_rad_s=130", "controller.resonance_guard.band_hz=[8,25]",
            "controller.resonance_guard.lobes=4"] if a.plain
           else ["controller.sensors.speed_estimator=interval", "controller.sensors.speed_filter_rad_s=null"])
    if a.pull_rad_s is not None:
        est.append(f"controller.sensors.interval_pull_rad_s={a.pull_rad_s}")
    if a.bias_gain is not None:
        est.append(f"controller.sensors.interval_bias_gain={a.bias_gain}")
    cfg = load_config([ROOT / "config/paper-rig.yaml", ROOT / "config/noise-aware.yaml"], est + a.set)
    pc = load_plant([ROOT / "config/plant/paper-rig.yaml"], a.plant_set)
    pc.seed = a.seed
    d = pc.driver
    cyc = load_cycle(d.cycle, d.speed_scale, d.min_speed_mps)
    from vvdyno_rt.control.core import Controller

    ctl = Controller.from_config(cfg)
    r = sim.run(cfg, pc, duration_s=a.duration, cycle=cyc, controller=ctl)
    m = r.metrics
    out = dict(estimator="reading, low-passed (noise-aware before)" if a.plain else "interval", set=a.set, plant_set=a.plant_set,
               duration_s=a.duration, seed=a.seed,
               **{k: m.get(k) for k in ("torque_err_true_fullband_std_nm", "torque_err_true_below_10hz_std_nm",
                                        "torque_err_true_above_10hz_std_nm", "torque_err_true_bands_nm",
                                        "speed_track_rms_rpm", "dyno_torque_noise_nm", "fault", "fault_t_s",
                                        "resonance_fallback_at_s")})
    if ctl.speed_est is not None:
        out["clamped_fraction"] = ctl.speed_est.clamped / max(ctl.speed_est.n, 1)
        out["bias_nm"] = ctl.speed_est.bias
    print(json.dumps(out, indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
