"""The speed the feedback sees, from an encoder that rounds: the shaft's physics held inside the reading's interval.

The cell reports w_meas = round(w / r) r (sensors.speed_resolution_rpm r), so the true speed lies in
[w_meas - h, w_meas + h], h = r / 2 (+ margin_sigma x the encoder's own noise, sensors.speed_noise_std_rpm). A
low-pass on the reading (sensors.speed_filter_rad_s) keeps those steps off the swashplate at the price of phase,
which caps the feedback's gain; this estimator (sensors.speed_estimator: interval) keeps them off without it. Per tick:

    predict  w' = w + dt (T_veh + K x dP/dP_nom - b w + bias) / J_shaft     the shaft (docs/physics.md#sign-conventions); T_veh the
             observer's feedforward estimate, x a first-order model (pole a) of the swashplate driven by the
             command last sent, K, a, b the feedforward's
    clamp    w' into [w_meas - h, w_meas + h]; the correction c teaches the bias (bias += bias_gain J_shaft / dt c,
             within +-K, the dyno's full-scale torque): what the model lacks (K's error, the efficiencies, the drag)
             is learned where it shows
    pull     w' += k (w_meas - w'), k = 1 - exp(-pull_rad_s dt): a slow pull to the reading's centre

On a held sample (no new cell frame this tick) only the prediction runs: the held reading's interval is an older
sample's. Where the model is right the estimate is the true speed (one sample late, like the reading) with neither
the steps nor a filter's lag; `design` therefore computes the margins on the raw reading (no speed low-pass). The
loop is nonlinear: those margins describe its linear surrogate, and bench/bench_interval_speed.py measures the loop
itself (K +-20 % and x1.5, cell delay, compliant shafts, noise, seeds). It relies on the encoder ROUNDING its
speed (the emulator's cell, a speed computed and then quantized); a counting encoder that differences floor-quantized
positions needs a position interval instead.

Pure: no clock, no I/O; plain floats.
"""

from __future__ import annotations

import math

from vvdyno_rt.control.feedforward import k_at_pressure
from vvdyno_rt.control.params import IntervalSpeedParams  # noqa: F401 - its parameters (a plain dataclass)


class IntervalSpeed:
    __slots__ = ("half", "j", "dt", "k_pull", "g_bias", "k", "b", "dp_nom", "ea", "bias_max", "w", "x", "bias", "clamped",
                 "n")

    def __init__(self, p: IntervalSpeedParams, *, j_shaft: float, k_nm_per_u: float, a_rad_s: float,
                 damping_nms_per_rad: float, dp_nominal_pa: float, dt: float):
        self.half = 0.5 * p.resolution_rad_s + p.margin_sigma * p.noise_std_rad_s
        self.j, self.dt = j_shaft, dt
        self.k_pull = 1.0 - math.exp(-p.pull_rad_s * dt)
        self.g_bias = p.bias_gain * j_shaft / dt
        self.k, self.b, self.dp_nom = k_nm_per_u, damping_nms_per_rad, dp_nominal_pa
        self.ea = 1.0 - math.exp(-a_rad_s * dt)
        self.bias_max = abs(k_nm_per_u)  # the dyno's full-scale torque: a larger "bias" is a broken model, not a bias
        self.w = self.x = self.bias = 0.0
        self.clamped = self.n = 0  # ticks whose prediction the interval corrected / ticks with a new sample

    def reset(self, w: float, u_now: float, keep_bias: bool = False) -> None:
        """Start at the reading w with the swashplate at u_now; keep_bias: a resume (the rig did not change)."""
        self.w = w
        self.x = u_now
        if not keep_bias:
            self.bias = 0.0

    def step(self, w_meas: float, t_veh: float, u_last: float, dp_pa: float, fresh: bool = True) -> float:
        x = self.x = self.x + self.ea * (u_last - self.x)  # the swashplate, driven by the command last sent
        k = k_at_pressure(self.k, dp_pa, self.dp_nom)  # (the true torque scales with dP, compensated or not)
        w = self.w
        p = w + self.dt * (t_veh + k * x - self.b * w + self.bias) / self.j
        if fresh:
            self.n += 1
            lo = w_meas - self.half
            hi = w_meas + self.half
            c = 0.0
            if p < lo:
                c, p = lo - p, lo
            elif p > hi:
                c, p = hi - p, hi
            if c != 0.0:
                self.clamped += 1
                b, bm = self.bias + self.g_bias * c, self.bias_max
                self.bias = bm if b > bm else -bm if b < -bm else b
            p += self.k_pull * (w_meas - p)
        self.w = p
        return p
