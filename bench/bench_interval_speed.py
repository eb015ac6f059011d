"""Research harness (issue 11, the 0-10 Hz target): a quantization-aware speed for the feedback. The CLI never builds it.

What it tests. On noise-aware the 10-500 Hz error is mostly the encoder's 0.1 rpm steps through the speed loop, and
that, not the phase margin, is what keeps the loop gain (and so the 0-10 Hz error) where it is: with a 0.05 rpm
encoder in the plant and in sensors.*, noise-aware with feedback omega_n 180 rad/s (PM 48.0 deg discrete) meets every
band target of issue 11 on the full cycle (README). The cell reports round(w / r) r one sample late, so the true
speed is inside [w_meas - r/2, w_meas + r/2]: this estimator predicts the speed from the shaft's physics
(J_shaft dw/dt = T_ff + K x dP/dP_nom + bias, x a model of the swashplate driven by the command sent, T_ff the
feedforward's Kalman estimate of the vehicle torque), clamps the prediction into that interval, learns the bias from
the clamp's corrections and pulls gently (pull_rad_s) to the reading. The feedback sees that speed instead of the
low-passed reading.

Why it is not in the product. It is nonlinear: `design`'s margins do not describe the loop it closes (inside the
interval the feedback sees the model, not the shaft), and it is unmeasured on a compliant shaft, with a K mismatch
beyond the rig's, on a bus, and in `verify`. Those are the next steps.

    python bench/bench_interval_speed.py [--duration S] [--set k=v ...] [--plant-set k=v ...] [--plain]

Prints one JSON object: the full-band error, 0-10 / 10-500 Hz, the four bands, speed RMS, dyno torque noise, fault,
for noise-aware with the estimator (or without: --plain), full UDDS x 0.65, seed 1 unless told.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from vvdyno_rt import sim  # noqa: E402
from vvdyno_rt.config import load_config, load_plant  # noqa: E402
from vvdyno_rt.cycles import load_cycle  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=None, help="seconds (default: the whole cycle)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--set", action="append", default=[], help="controller override (dotted.path=value)")
    ap.add_argument("--plant-set", action="append", default=[], help="emulator override (dotted.path=value)")
    ap.add_argument("--pull-rad-s", type=float, default=20.0)
    ap.add_argument("--bias-gain", type=float, default=0.01)
    ap.add_argument("--plain", action="store_true", help="noise-aware as shipped (the low-passed reading)")
    a = ap.parse_args()
    est = [] if a.plain else ["controller.sensors.speed_estimator=interval", "controller.sensors.speed_filter_rad_s=null",
                              f"controller.sensors.interval_pull_rad_s={a.pull_rad_s}",
                              f"controller.sensors.interval_bias_gain={a.bias_gain}"]
    cfg = load_config([ROOT / "config/paper-rig.yaml", ROOT / "config/noise-aware.yaml"], est + a.set)
    pc = load_plant([ROOT / "config/plant/paper-rig.yaml"], a.plant_set)
    pc.seed = a.seed
    d = pc.driver
    cyc = load_cycle(d.cycle, d.speed_scale, d.min_speed_mps)
    from vvdyno_rt.control.core import Controller

    ctl = Controller.from_config(cfg)
    r = sim.run(cfg, pc, duration_s=a.duration, cycle=cyc, controller=ctl)
    m = r.metrics
    out = dict(estimator="lowpass (as shipped)" if a.plain else "interval", set=a.set, plant_set=a.plant_set,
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
