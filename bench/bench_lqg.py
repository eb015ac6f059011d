"""Research harness (docs/controller.md#noise-aware-layer), not product code: the whole controller as ONE H2 (LQG) design, in the closed-loop sim
against config/noise-aware.yaml, same plant, same seed.

    python bench/bench_lqg.py [--duration S] [--rz W] [--ru W] [--q-beta Q] [--only lqg|noise_aware]

Why: the noise-aware controller (two Kalman filters, eq. 15 feedforward, a speed loop designed apart) sits on a
front where its error below and above 10 Hz trade one for the other (lo^2 + hi^2 ~ const over ~120 tunings), short
of the 0-10 Hz target of docs/measurements.md. The error is e = J_veh dw/dt + T_drag - T_veh = (J_veh / J_shaft)(T_dyno - T_dyno*):
34x the dyno torque's miss of the ideal one, so the design that minimizes E[e^2] over everything at once is an H2
problem on the rig's linear model:
    states  w, x (swashplate), T_veh = wp/(s+wp) d, d' = r, r' = -wd r + wd xi (the demand: a random walk below wd,
            its rate smooth above: the emulator's T_veh spectrum is ~f^-2 below 0.3 Hz and ~f^-6 above 2 Hz),
            z = int(e)/J_veh (the speed's drift from the road's), beta (a slow dyno-side torque error: K, efficiency),
            D = T_drag(w_v) (measured exactly), u_d (one tick of command delay)
    measure T_meas (cell noise + resolution), w (encoder resolution), D
    cost    e^2 + rz z^2 + ru u^2 per tick
LQR (DARE) + current-form Kalman (DARE), computed at start-up with scipy; per tick a 9-state matrix update.
Not in the product: no adaptive gain, no saturation recovery, no tests. The CLI never builds it. Its loop broken at the
command has a phase margin of ~31 deg at ~75 rad/s (printed under "loop"), where our designs are held to >= 45 deg
(commission.MIN_PHASE_MARGIN_DEG): part of what it gains is margin given away.
--q-ltr (loop transfer recovery: fictitious noise on the command) buys the margin back, and with it the error:
full cycle at --q-ltr 2e-4, PM 47.7 deg: 0-10 Hz 0.77, 10-500 Hz 1.12 N m (noise-aware at PM 47.6: 0.98 / 0.98).
Prints one JSON object with both controllers' metrics.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np
from scipy.linalg import expm, solve_discrete_are

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from vvdyno_rt.offline import sim  # noqa: E402
from vvdyno_rt.config import load_config, load_plant  # noqa: E402
from vvdyno_rt.control.core import Controller, Step  # noqa: E402
from vvdyno_rt.cycles import load_cycle  # noqa: E402
from vvdyno_rt.flags import FLAG_SAT_HIGH, FLAG_SAT_LOW  # noqa: E402

# the demand model, fitted to the emulator's T_veh on UDDS x 0.65 (Welch PSD of t_veh_true: 2.2e3 (N m)^2/Hz at
# 0.1 Hz, 0.99 at 1 Hz, 2.1e-3 at 3 Hz, 2.3e-6 at 10 Hz)
Q_DEMAND = 434.0  # (N m)^2/s: the random walk's intensity (two-sided)
W_DEMAND_RATE = 1.9  # rad/s: the corner above which the demand's rate is smooth
LEAK = 0.02  # rad/s: the uncontrollable states' leak (a DARE needs them stable)


def design(p, rz: float, ru: float, q_beta: float, rdu: float = 0.0, q_ltr: float = 0.0):  # noqa: ANN001
    dt, js, jt, jv = p.dt_s, p.j_shaft_kgm2, p.observer.j_trans, p.vehicle.j_veh_kgm2
    ff, m = p.feedforward, p.observer.model
    k, a, b, wp = ff.k_nm_per_u, ff.a_rad_s, ff.damping_nms_per_rad, m.powertrain_bandwidth_rad_s
    # states 0 w, 1 x, 2 T, 3 d, 4 r, 5 z, 6 beta, 7 D
    ce = np.array([-(jv / js) * b, (jv / js) * k, jv / js - 1.0, 0, 0, 0, jv / js, 1.0])
    n = 8
    ac = np.zeros((n, n))
    bc = np.zeros((n, 1))
    gc = np.zeros((n, 3))
    ac[0, :3] = [-b / js, k / js, 1.0 / js]
    ac[0, 6] = 1.0 / js
    ac[1, 1] = -a
    bc[1, 0] = a
    ac[2, 2], ac[2, 3] = -wp, wp
    ac[3, 3], ac[3, 4] = -LEAK, 1.0
    ac[4, 4] = -W_DEMAND_RATE
    gc[4, 0] = W_DEMAND_RATE
    ac[5] = ce / jv
    ac[5, 5] = -LEAK
    ac[6, 6] = -LEAK
    gc[6, 1] = 1.0
    ac[7, 7] = -LEAK
    gc[7, 2] = 1.0
    mm = np.zeros((n + 1, n + 1))
    mm[:n, :n], mm[:n, n:] = ac, bc
    ex = expm(mm * dt)
    ad, bd = ex[:n, :n], ex[:n, n:]
    v = np.zeros((2 * n, 2 * n))
    v[:n, :n] = -ac
    v[:n, n:] = gc @ np.diag([Q_DEMAND, q_beta, 100.0]) @ gc.T
    v[n:, n:] = ac.T
    fv = expm(v * dt)
    qd = fv[n:, n:].T @ fv[:n, n:]
    nn = n + 1  # + the command delay
    A = np.zeros((nn, nn))
    A[:n, :n], A[:n, n:] = ad, bd
    B = np.zeros((nn, 1))
    B[n, 0] = 1.0
    qw = np.zeros((nn, nn))
    qw[:n, :n] = 0.5 * (qd + qd.T)
    qw[n, n] += q_ltr  # loop transfer recovery: a fictitious noise on the command the filter must not trust its model of
    C = np.zeros((3, nn))
    C[0, :3] = [(jt / js) * b, -(jt / js) * k, 1.0 - jt / js]  # T_meas = T - J_trans dw/dt
    C[0, 6] = -(jt / js)
    C[1, 0] = 1.0
    C[2, 7] = 1.0
    R = np.diag([m.torque_var, max(m.speed_var, 1e-12), 1e-6])
    cea = np.append(ce, 0.0)
    qc = np.outer(cea, cea)
    qc[5, 5] += rz
    # + rdu (u - u_prev)^2: u_prev is the delay state (index n)
    qc[n, n] += rdu
    rr = np.array([[ru + rdu]])
    sx = np.zeros((nn, 1))
    sx[n, 0] = -rdu
    P = solve_discrete_are(A, B, qc + 1e-8 * np.eye(nn), rr, s=sx, balanced=False)
    F = np.linalg.solve(rr + B.T @ P @ B, B.T @ P @ A + sx.T)
    S = solve_discrete_are(A.T, C.T, qw + 1e-14 * np.eye(nn), R)
    M = S @ C.T @ np.linalg.inv(C @ S @ C.T + R)
    return A, B[:, 0], C, F[0], M


def loop_margins(A, B, C, F, M, dt: float) -> dict:  # noqa: ANN001
    """The loop broken at the command (plant input): L(z) = -K(z) G(z), G: u -> (T_meas, w, D), K: the LQG (current-form
    Kalman + LQR) from y to u. Its crossover and phase margin, and every phase crossover's gain margin."""
    n = A.shape[0]
    eye = np.eye(n)
    bf = A - np.outer(B, F)
    ak, bk = bf @ (eye - M @ C), bf @ M
    ck, dk = -F @ (eye - M @ C), -F @ M
    w = np.logspace(-2, math.log10(math.pi / dt * 0.999), 6000)
    lz = np.empty(len(w), complex)
    for i, wi in enumerate(w):
        z = np.exp(1j * wi * dt)
        lz[i] = -(ck @ np.linalg.solve(z * eye - ak, bk) + dk) @ (C @ np.linalg.solve(z * eye - A, B))
    mag, ph = np.abs(lz), np.unwrap(np.angle(lz))
    out: dict = {"crossover_rad_s": None, "phase_margin_deg": None}
    idx = np.where((mag[:-1] >= 1.0) & (mag[1:] < 1.0))[0]
    if idx.size:
        i = idx[0]
        out["crossover_rad_s"] = round(float(w[i]), 1)
        out["phase_margin_deg"] = round((180.0 + math.degrees(ph[i]) + 180.0) % 360.0 - 180.0, 1)
    sh = np.floor((ph + math.pi) / (2 * math.pi))
    cr = np.where(sh[:-1] != sh[1:])[0]
    out["gain_margins_db_at_rad_s"] = [[round(-20 * math.log10(mag[i]), 1), round(float(w[i]), 1)] for i in cr]
    out["loop_gain_at_hz"] = {f"{f:g}": round(float(np.interp(2 * math.pi * f, w, mag)), 3) for f in (0.3, 1, 3, 10, 30)}
    return out


class LqgController(Controller):
    """Controller's interface (reset/step/last/flags), the LQG inside; its virtual vehicle runs on the LQG's T_veh."""

    def __init__(self, p, rz: float, ru: float, q_beta: float, rdu: float = 0.0, q_ltr: float = 0.0):  # noqa: ANN001
        super().__init__(p)
        self.A, self.B, self.C, self.F, self.M = design(p, rz, ru, q_beta, rdu, q_ltr)
        self.xp = np.zeros(self.A.shape[0])

    def reset(self, w, t_meas_raw, dp_pa, u_now=None, resume=False):  # noqa: ANN001
        super().reset(w, t_meas_raw, dp_pa, u_now, resume)
        t = self.t_sign * t_meas_raw - self.t_offset
        self.xp = np.zeros(self.A.shape[0])
        self.xp[0], self.xp[2], self.xp[3] = w, t, t
        self.xp[1] = self.xp[8] = self.u
        self.xp[7] = self.vehicle.road.torque(w)

    def step(self, w, t_meas_raw, dp_pa):  # noqa: ANN001
        if not (math.isfinite(w) and math.isfinite(t_meas_raw) and math.isfinite(dp_pa)):
            return super().step(w, t_meas_raw, dp_pa)  # its NONFINITE path: the safe command
        t_meas = self.t_sign * t_meas_raw - self.t_offset
        drag = self.vehicle.road.torque(self.last.w_v)
        xf = self.xp + self.M @ (np.array([t_meas, w, drag]) - self.C @ self.xp)
        t_hat = float(xf[2])
        w_v = self.vehicle.step(t_hat)
        ff = self.ff
        kp = ff.dp_nom / dp_pa if ff.pressure_comp and dp_pa > 0.1 * ff.dp_nom else 1.0
        u_lin = float(-(self.F @ xf))
        u = u_lin * kp
        flags = 0
        if u > self.u_max:
            u, flags = self.u_max, FLAG_SAT_HIGH
        elif u < self.u_min:
            u, flags = self.u_min, FLAG_SAT_LOW
        self.xp = self.A @ xf + self.B * (u / kp)
        self.u, self.flags = u, flags
        self.last = Step(u, w_v, t_hat, 0.0, 0.0, u_lin, flags)
        return self.last


KEYS = ("torque_err_true_fullband_std_nm", "torque_err_true_below_10hz_std_nm", "torque_err_true_above_10hz_std_nm",
        "torque_err_true_bands_nm", "torque_err_true_mean_nm", "speed_track_rms_rpm", "road_fidelity_rms_rpm",
        "dyno_torque_noise_nm", "u_noise_above_10hz", "u_saturated_fraction", "realtime_factor")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=0.0, help="seconds (0: the whole cycle)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--rz", type=float, default=1e3)
    ap.add_argument("--ru", type=float, default=1e-5)
    ap.add_argument("--q-beta", type=float, default=0.01)
    ap.add_argument("--rdu", type=float, default=0.0, help="cost on the command's change per tick")
    ap.add_argument("--q-ltr", type=float, default=0.0, help="loop transfer recovery: fictitious command noise (U^2 per tick)")
    ap.add_argument("--plant-set", action="append", default=[])
    ap.add_argument("--only", choices=("lqg", "noise_aware"))
    a = ap.parse_args()
    cfg = load_config([ROOT / "config/paper-rig.yaml", ROOT / "config/noise-aware.yaml"], [])
    out: dict = {"duration_s": a.duration or None, "seed": a.seed, "rz": a.rz, "ru": a.ru, "q_beta": a.q_beta, "rdu": a.rdu, "q_ltr": a.q_ltr,
                 "plant_set": a.plant_set}
    for name in ("noise_aware", "lqg"):
        if a.only and a.only != name:
            continue
        pc = load_plant([ROOT / "config/plant/paper-rig.yaml"], a.plant_set)
        pc.seed = a.seed
        d = pc.driver
        ctl = None
        if name == "lqg":
            from vvdyno_rt.control.from_config import controller

            ctl = LqgController(controller(cfg), a.rz, a.ru, a.q_beta, a.rdu, a.q_ltr)
        r = sim.run(cfg, pc, duration_s=a.duration or None, cycle=load_cycle(d.cycle, d.speed_scale, d.min_speed_mps),
                    controller=ctl)
        out[name] = {k: r.metrics.get(k) for k in KEYS}
        if name == "lqg":
            out[name]["loop"] = loop_margins(ctl.A, ctl.B, ctl.C, ctl.F, ctl.M, cfg.loop.dt_s)
        else:
            d = Controller.from_config(cfg).design.checks["discrete"]
            out[name]["loop"] = {"crossover_rad_s": d["crossover_rad_s"], "phase_margin_deg": d["phase_margin_deg"],
                                 "gain_margin_db": d["gain_margin_db"]}
        out[name]["faults"] = [ev for ev in r.events if ev[1] in ("error", "critical")][:3] if hasattr(r, "events") else None
    print(json.dumps(out, indent=1, default=str))


if __name__ == "__main__":
    main()
