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
from vvdyno_rt.control.core import Controller  # noqa: E402
from vvdyno_rt.cycles import load_cycle  # noqa: E402
from vvdyno_rt.units import RPM_RAD_S  # noqa: E402


class IntervalSpeed:
    """Wraps the controller's observer (duck-typed: the Controller reads t_ff, t_rate, w_fb, w_hat after step) and
    replaces w_fb by the interval estimate. Pure: no clock, no I/O; the controller's last command is read from it."""

    def __init__(self, inner, ctl: Controller, resolution_rad_s: float, j_shaft: float, dt: float,
                 pull_rad_s: float = 20.0, bias_gain: float = 0.01):
        self.inner, self.ctl = inner, ctl
        self.order = inner.order
        self.half = 0.5 * resolution_rad_s
        self.j, self.dt = j_shaft, dt
        self.kp = 1.0 - math.exp(-pull_rad_s * dt)
        self.gb = bias_gain * j_shaft / dt
        ff = ctl.ff
        self.k, self.dp_nom = ff.k, ff.dp_nom
        self.ea = 1.0 - math.exp(-ctl.a_rad_s * dt)
        self.x = self.bias = 0.0
        self.w = 0.0
        self.dp = ff.dp_nom
        self.clamped = self.n = 0

    def __getattr__(self, name):  # t_hat, t_ff, t_rate, w_hat ... from the wrapped observer
        return getattr(self.inner, name)

    def reset(self, w: float, t_meas: float) -> None:
        self.inner.reset(w, t_meas)
        self.w = self.w_fb = w
        self.bias = 0.0  # (x: the controller sets it to its start command once that is known, below)

    def step(self, t_meas: float, w: float) -> float:
        t = self.inner.step(t_meas, w)
        self.x += self.ea * (self.ctl.u - self.x)  # the swashplate, driven by the command last sent
        acc = (self.inner.t_ff + self.k * self.x * self.dp / self.dp_nom + self.bias) / self.j
        p = self.w + self.dt * acc
        lo, hi = w - self.half, w + self.half
        c = (lo - p) if p < lo else (hi - p) if p > hi else 0.0
        x = p + c
        self.n += 1
        if c != 0.0:
            self.clamped += 1
            self.bias += self.gb * c
        x += self.kp * (w - x)
        self.w = self.w_fb = x
        return t


class IntervalController(Controller):
    def __init__(self, cfg, pull_rad_s: float, bias_gain: float):  # noqa: ANN001 - a Config
        from vvdyno_rt.control.from_config import controller

        super().__init__(controller(cfg))
        self.observer = IntervalSpeed(self.observer, self, cfg.controller.sensors.speed_resolution_rpm * RPM_RAD_S,
                                      cfg.rig.j_shaft_kgm2, cfg.loop.dt_s, pull_rad_s, bias_gain)

    def reset(self, *args, **kwargs) -> None:
        super().reset(*args, **kwargs)
        self.observer.x = self.u  # the swashplate model starts where the controller's command does

    def step(self, w: float, t_meas_raw: float, dp_pa: float):  # noqa: ANN201
        self.observer.dp = dp_pa
        return super().step(w, t_meas_raw, dp_pa)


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
    cfg = load_config([ROOT / "config/paper-rig.yaml", ROOT / "config/noise-aware.yaml"], a.set)
    pc = load_plant([ROOT / "config/plant/paper-rig.yaml"], a.plant_set)
    pc.seed = a.seed
    d = pc.driver
    cyc = load_cycle(d.cycle, d.speed_scale, d.min_speed_mps)
    ctl = None if a.plain else IntervalController(cfg, a.pull_rad_s, a.bias_gain)
    r = sim.run(cfg, pc, duration_s=a.duration, cycle=cyc, controller=ctl)
    m = r.metrics
    out = dict(estimator="lowpass (as shipped)" if a.plain else "interval", set=a.set, plant_set=a.plant_set,
               duration_s=a.duration, seed=a.seed,
               **{k: m.get(k) for k in ("torque_err_true_fullband_std_nm", "torque_err_true_below_10hz_std_nm",
                                        "torque_err_true_above_10hz_std_nm", "torque_err_true_bands_nm",
                                        "speed_track_rms_rpm", "dyno_torque_noise_nm", "fault")})
    if ctl is not None:
        out["clamped_fraction"] = ctl.observer.clamped / max(ctl.observer.n, 1)
        out["bias_nm"] = ctl.observer.bias
    print(json.dumps(out, indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
