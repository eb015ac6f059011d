"""Torque observer (paper eq. 14, signs per docs/physics.md#sign-conventions), discretized exactly (ZOH) once at start-up.

    J_trans dŵ/dt = T̂_veh - T_meas + L1 (w - ŵ)
    dT̂_veh/dt    = [Ṫ̂_veh] + L2 (w - ŵ)
   (dṪ̂_veh/dt    = L3 (w - ŵ))                  order 3: a torque-rate state

All poles at -p: order 2: L1 = 2 p J, L2 = p^2 J; order 3: L1 = 3 p J, L2 = 3 p^2 J, L3 = p^3 J.
Inputs u = (T_meas, w); the step returns the estimate after the update (held-input prediction).
"""

from __future__ import annotations

import numpy as np
from vvdyno_rt.control.linalg import expm


def observer_matrices(j_trans: float, pole: float, order: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Continuous (A, B) with state (ŵ, T̂[, Ṫ̂]) and input (T_meas, w)."""
    J = j_trans
    p = pole
    if order == 2:
        l1, l2 = 2 * p * J, p * p * J
        A = np.array([[-l1 / J, 1 / J], [-l2, 0.0]])
        B = np.array([[-1 / J, l1 / J], [0.0, l2]])
    elif order == 3:
        l1, l2, l3 = 3 * p * J, 3 * p * p * J, p**3 * J
        A = np.array([[-l1 / J, 1 / J, 0.0], [-l2, 0.0, 1.0], [-l3, 0.0, 0.0]])
        B = np.array([[-1 / J, l1 / J], [0.0, l2], [0.0, l3]])
    else:
        raise ValueError("observer order must be 2 or 3")
    return A, B


def zoh(A: np.ndarray, B: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretization via the block matrix exponential."""
    n, m = B.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n] = A
    M[:n, n:] = B
    E = expm(M * dt)
    return E[:n, :n], E[:n, n:]


class TorqueObserver:
    """Plain-float realisation; step() costs a handful of multiply-adds."""

    __slots__ = ("order", "_ad", "_bd", "w_hat", "t_hat", "t_rate", "w_fb", "_kw")

    @property
    def t_ff(self) -> float:
        """The estimate the feedforward uses: the same as the virtual vehicle's (kalman.NoiseAwareObserver differs)."""
        return self.t_hat

    def __init__(self, j_trans: float, pole: float, dt: float, order: int = 2):
        A, B = observer_matrices(j_trans, pole, order)
        Ad, Bd = zoh(A, B, dt)
        self.order = order
        self._ad = tuple(float(x) for x in Ad.ravel())
        self._bd = tuple(float(x) for x in Bd.ravel())
        self.w_hat = 0.0
        self.t_hat = 0.0
        self.t_rate = 0.0
        self.w_fb = 0.0  # the speed the feedback sees (set_speed_filter: low-passed)
        self._kw = 1.0

    def set_speed_filter(self, rad_s: float | None, dt: float) -> None:
        from vvdyno_rt.control.kalman import speed_filter_gain

        self._kw = speed_filter_gain(rad_s, dt)

    def reset(self, w: float, t_meas: float) -> None:
        self.w_hat = w
        self.t_hat = t_meas
        self.t_rate = 0.0
        self.w_fb = w

    def step(self, t_meas: float, w: float) -> float:
        kw = self._kw
        self.w_fb = w if kw == 1.0 else self.w_fb + kw * (w - self.w_fb)
        x0, x1 = self.w_hat, self.t_hat
        if self.order == 2:
            a00, a01, a10, a11 = self._ad
            b00, b01, b10, b11 = self._bd
            self.w_hat = a00 * x0 + a01 * x1 + b00 * t_meas + b01 * w
            self.t_hat = a10 * x0 + a11 * x1 + b10 * t_meas + b11 * w
        else:
            x2 = self.t_rate
            a = self._ad
            b = self._bd
            self.w_hat = a[0] * x0 + a[1] * x1 + a[2] * x2 + b[0] * t_meas + b[1] * w
            self.t_hat = a[3] * x0 + a[4] * x1 + a[5] * x2 + b[2] * t_meas + b[3] * w
            self.t_rate = a[6] * x0 + a[7] * x1 + a[8] * x2 + b[4] * t_meas + b[5] * w
        return self.t_hat
