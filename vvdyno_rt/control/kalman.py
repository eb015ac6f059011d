"""Noise-aware torque observer: a steady-state Kalman filter designed once, at start-up, from a stated noise model.

States x = (w, T_veh, Ṫ_veh), inputs u = (T_meas, w_meas) as in the eq. 14 observer (signs per docs/physics.md#sign-conventions):
    J_trans dw/dt = T_veh - T_meas            (T_meas = the cell's reading: its noise drives w, as in the shaft)
    dT_veh/dt     = Ṫ_veh
    dṪ_veh/dt     = -w_pt Ṫ_veh + w_pt xi     (T_veh = the powertrain's lag, bandwidth w_pt, of a demand that
                                               moves as a random walk: d(demand)/dt = xi, intensity q = walk^2)
    w_meas        = w + v                     (the encoder: white, its resolution's q^2/12 plus its own noise)
The cell's noise (white, noise^2 + resolution^2/12 per sample, held over the period) enters w like the torque
does. The discrete model is the exact ZOH of the above, the process noise by Van Loan; the gain is the
steady-state (DARE) one of the one-step predictor, so per tick the filter is x' = A x + B (T_meas, w) like the
pole-placed observer: 9 + 6 multiply-adds, no matrices, no clock, no I/O.

What the model buys: a vehicle's torque has little above a few Hz (a powertrain's bandwidth) and the cell's noise is
white, so the filter passes the torque and not the noise; the torque-rate state keeps it free of lag on ramps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from vvdyno_rt.control.linalg import expm
from vvdyno_rt.control.params import NoiseModel, ObserverParams  # noqa: F401 - the observer's parameters (plain dataclasses)


def model_matrices(j_trans: float, m: NoiseModel) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Continuous (A, B_u, G): dx/dt = A x + B_u T_meas + G xi."""
    wp = m.powertrain_bandwidth_rad_s
    A = np.array([[0.0, 1.0 / j_trans, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, -wp]])
    Bu = np.array([[-1.0 / j_trans], [0.0], [0.0]])
    G = np.array([[0.0], [0.0], [wp]])
    return A, Bu, G


def discretize(A: np.ndarray, Bu: np.ndarray, G: np.ndarray, q: float, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(Ad, Bd, Qd): exact ZOH of A, Bu and the process noise G q G^T by Van Loan."""
    n = A.shape[0]
    M = np.zeros((n + 1, n + 1))
    M[:n, :n] = A
    M[:n, n:] = Bu
    E = expm(M * dt)
    Ad, Bd = E[:n, :n], E[:n, n:]
    V = np.zeros((2 * n, 2 * n))
    V[:n, :n] = -A
    V[:n, n:] = G @ G.T * q
    V[n:, n:] = A.T
    F = expm(V * dt)
    Qd = F[n:, n:].T @ F[:n, n:]
    return Ad, Bd, 0.5 * (Qd + Qd.T)


@dataclass
class KalmanDesign:
    ad: np.ndarray  # the filter's state matrix A - L C (predictor form)
    bd: np.ndarray  # columns: T_meas, w_meas
    gain: np.ndarray  # L (3 x 1)
    p: np.ndarray  # steady a-priori covariance
    poles: np.ndarray  # eigenvalues of A - L C (z plane)
    dt: float

    def poles_rad_s(self) -> list[float]:
        """|s| of the filter's poles (s = ln z / dt): its bandwidths."""
        return [float(abs(np.log(complex(z)) / self.dt)) for z in self.poles]

    def torque_transfer(self, f_hz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(T_meas -> T_hat, w_meas -> T_hat) frequency responses at f_hz."""
        z = np.exp(2j * np.pi * np.asarray(f_hz, float) * self.dt)
        out = np.empty((2, len(z)), complex)
        eye = np.eye(self.ad.shape[0])
        for i, zi in enumerate(z):
            h = np.linalg.solve(zi * eye - self.ad, self.bd)
            out[:, i] = h[1, :]
        return out[0], out[1]


def design(j_trans: float, m: NoiseModel, dt: float) -> KalmanDesign:
    """Steady-state Kalman predictor for the model above."""
    A, Bu, G = model_matrices(j_trans, m)
    q = m.demand_walk_nm_per_sqrt_s**2
    Ad, Bd, Qd = discretize(A, Bu, G, q, dt)
    # the cell's noise: T_meas = T_true + n, n white per sample, held over the period -> Bd n Bd^T
    Qd = Qd + Bd @ Bd.T * m.torque_var
    C = np.array([[1.0, 0.0, 0.0]])
    R = np.array([[max(m.speed_var, 1e-18)]])
    # predictor gain from the DARE (dual: A^T, C^T)
    from scipy.linalg import solve_discrete_are  # design time, kalman only: the core imports without scipy

    P = solve_discrete_are(Ad.T, C.T, Qd + 1e-18 * np.eye(3), R)
    L = Ad @ P @ C.T @ np.linalg.inv(C @ P @ C.T + R)
    F = Ad - L @ C
    B = np.hstack([Bd, L])  # inputs (T_meas, w_meas)
    poles = np.linalg.eigvals(F)
    if not np.all(np.abs(poles) < 1.0):
        raise ValueError(f"Kalman design unstable: |z| = {np.abs(poles)}")
    return KalmanDesign(ad=F, bd=B, gain=L, p=P, poles=poles, dt=dt)


class KalmanObserver:
    """The steady-state filter in plain floats; the same interface as observer.TorqueObserver (order 3)."""

    __slots__ = ("order", "design", "_ad", "_bd", "w_hat", "t_hat", "t_rate")

    def __init__(self, j_trans: float, model: NoiseModel, dt: float):
        self.design = design(j_trans, model, dt)
        self.order = 3
        self._ad = tuple(float(x) for x in self.design.ad.ravel())
        self._bd = tuple(float(x) for x in self.design.bd.ravel())
        self.w_hat = 0.0
        self.t_hat = 0.0
        self.t_rate = 0.0

    def reset(self, w: float, t_meas: float) -> None:
        self.w_hat = w
        self.t_hat = t_meas
        self.t_rate = 0.0

    def step(self, t_meas: float, w: float) -> float:
        x0, x1, x2 = self.w_hat, self.t_hat, self.t_rate
        a = self._ad
        b = self._bd
        self.w_hat = a[0] * x0 + a[1] * x1 + a[2] * x2 + b[0] * t_meas + b[1] * w
        self.t_hat = a[3] * x0 + a[4] * x1 + a[5] * x2 + b[2] * t_meas + b[3] * w
        self.t_rate = a[6] * x0 + a[7] * x1 + a[8] * x2 + b[4] * t_meas + b[5] * w
        return self.t_hat


class NoiseAwareObserver:
    """Two steady-state Kalman filters on the same inputs, for the two places the estimate goes:

    t_hat (the virtual vehicle's input, eq. 6): the filter designed on the stated noise model. Its noise reaches the
        eq. 5 error about 1:1 (J_veh dw_v/dt = T_hat - T_drag, and the speed loop makes the shaft follow w_v);
    t_ff (the feedforward's input, eq. 15): the filter designed on the same model with the cell's and the encoder's
        noise weighted by ff_noise_weight^2, (J_veh / J_shaft)^2 by default: noise in T_ff goes straight into the dyno
        torque, and the vehicle's side of the shaft feels a dyno torque error J_veh / J_shaft (~34) times as much as
        the road would; what the feedforward misses instead (its lag) is left to the speed loop, which removes it
        below its bandwidth. The weight is the design's, not a tuning knob: the ratio of what the two costs.
    t_rate is the feedforward filter's torque rate (for the prediction, if any)."""

    __slots__ = ("order", "fast", "slow", "gate", "gate_off", "tracking", "t_hat", "t_ff", "t_rate", "w_hat", "w_fb", "_kw")

    def __init__(self, j_trans: float, model: NoiseModel, dt: float, ff_noise_weight: float, gate_nm: float | None = None):
        self.order = 3
        self.gate = gate_nm if gate_nm else math.inf
        self.gate_off = self.gate / 4.0  # hysteresis: it follows the fast filter until the gap is back below this
        self.tracking = False
        self.fast = KalmanObserver(j_trans, model, dt)
        w2 = ff_noise_weight
        slow_model = NoiseModel(model.torque_noise_std_nm * w2, model.torque_resolution_nm * w2,
                                model.speed_noise_std_rad_s * w2, model.speed_resolution_rad_s * w2,
                                model.powertrain_bandwidth_rad_s, model.demand_walk_nm_per_sqrt_s)
        self.slow = KalmanObserver(j_trans, slow_model, dt)
        self.t_hat = self.t_ff = self.t_rate = self.w_hat = self.w_fb = 0.0
        self._kw = 1.0

    def set_speed_filter(self, rad_s: float | None, dt: float) -> None:
        self._kw = speed_filter_gain(rad_s, dt)

    def reset(self, w: float, t_meas: float) -> None:
        self.fast.reset(w, t_meas)
        self.slow.reset(w, t_meas)
        self.t_hat = self.t_ff = t_meas
        self.t_rate = 0.0
        self.tracking = False
        self.w_hat = self.w_fb = w

    def step(self, t_meas: float, w: float) -> float:
        kw = self._kw
        self.w_fb = w if kw == 1.0 else self.w_fb + kw * (w - self.w_fb)
        s = self.slow
        tf = s.step(t_meas, w)
        f = self.fast
        self.t_hat = t = f.step(t_meas, w)
        self.w_hat = f.w_hat
        d = t - tf
        g = self.gate_off if self.tracking else self.gate
        self.tracking = tr = d > g or d < -g
        if tr:
            # the two disagree by more than noise can explain: a real change (a tip-in), which the feedforward must
            # not meet with its filter's lag: it takes the fast filter's state and goes on filtering from there
            s.w_hat, s.t_hat, s.t_rate = f.w_hat, t, f.t_rate
            tf = t
        self.t_ff = tf
        self.t_rate = s.t_rate
        return t


def build_observer(p: ObserverParams):
    """The observer the Controller steps: t_hat (virtual vehicle), t_ff and t_rate (feedforward), w_fb (feedback)."""
    if p.kind == "kalman":
        obs = NoiseAwareObserver(p.j_trans, p.model, p.dt, p.ff_noise_weight, p.ff_gate_nm)
    else:
        from vvdyno_rt.control.observer import TorqueObserver

        obs = TorqueObserver(p.j_trans, p.pole_rad_s, p.dt, p.order)
    obs.set_speed_filter(p.speed_filter_rad_s, p.dt)
    return obs


def speed_filter_gain(rad_s: float | None, dt: float) -> float:
    """y += k (w - y): the exact ZOH of a first-order low-pass at rad_s (k = 1: no filter)."""
    return 1.0 - math.exp(-rad_s * dt) if rad_s else 1.0
