"""Road load and the virtual vehicle (paper eq. 3, 4, 6), at the transmission output shaft -- defined here once.

    v = w R_w / R_diff,   T_drag(w) = (R_w / R_diff) F_road(v)
    physical:  F = m g (C_rr cos(theta) sgn~(v) + sin(theta)) + 1/2 rho C_d A v|v|
    coastdown: F = A sgn~(v) + B v + C v|v|
sgn~ is a smooth sign (tanh over standstill_speed_mps), so the rolling terms do not chatter at v = 0.
The per-tick scalar forms (force, torque) serve the controller; the array forms (force_array, torque_array) and
road_speed serve the offline tools (metrics, verify, report) -- the same formula, not a copy of it.
"""

from __future__ import annotations

import math

import numpy as np

from vvdyno_rt.control.params import RoadLoadParams, VehicleParams


class RoadLoad:
    """F_road(v) as A sgn~(v) + B v + C v|v| + F_grade (physical terms reduce to the same form)."""

    __slots__ = ("a", "b", "c", "f_grade", "v_eps", "ratio")

    def __init__(self, p: RoadLoadParams):
        self.a, self.b, self.c = p.a_n, p.b_n_per_mps, p.c_n_per_mps2
        self.f_grade = p.f_grade_n
        self.v_eps = p.v_eps_mps
        self.ratio = p.ratio_m_per_rad

    @classmethod
    def from_config(cls, veh) -> RoadLoad:  # noqa: ANN001 - a vvdyno_rt.config.VehicleConfig
        from vvdyno_rt.control.from_config import road_load

        return cls(road_load(veh))

    def force(self, v: float) -> float:
        return self.a * math.tanh(v / self.v_eps) + self.b * v + self.c * v * abs(v) + self.f_grade

    def torque(self, w: float) -> float:
        """T_drag at the shaft for shaft speed w [rad/s]."""
        r = self.ratio
        v = w * r
        return r * (self.a * math.tanh(v / self.v_eps) + self.b * v + self.c * v * abs(v) + self.f_grade)

    def force_array(self, v: np.ndarray) -> np.ndarray:
        v = np.asarray(v, dtype=float)
        return self.a * np.tanh(v / self.v_eps) + self.b * v + self.c * v * np.abs(v) + self.f_grade

    def torque_array(self, w: np.ndarray) -> np.ndarray:
        return self.ratio * self.force_array(np.asarray(w, dtype=float) * self.ratio)


def road_speed(road: RoadLoad, j_veh: float, t_veh: np.ndarray, w0: float, *, dt: float | None = None,
               t: np.ndarray | None = None) -> np.ndarray:
    """The shaft speed the same vehicle would have on the road under the torque history t_veh: J_veh dw/dt =
    T_veh - T_drag(w) from w0, forward Euler on a uniform step dt or on the run's own time base t (real-time
    runs have uneven steps). out[i] is the speed at sample i, before t_veh[i] acts."""
    n = len(t_veh)
    if t is not None:
        hs = np.diff(np.asarray(t, dtype=float), append=float(t[-1]) if n else 0.0).tolist()
    elif dt is not None:
        hs = [dt] * n
    else:
        raise ValueError("road_speed: give dt or the time base t")
    out = np.empty(n)
    w = float(w0)
    inv_j = 1.0 / j_veh
    tq = road.torque
    for i, (tv, h) in enumerate(zip(np.asarray(t_veh, dtype=float).tolist(), hs)):
        out[i] = w
        w += h * inv_j * (tv - tq(w))
    return out


class VirtualVehicle:
    """J_veh dw_v/dt = T̂_veh - T_drag(w_v), integrated with Heun's method at the loop rate."""

    __slots__ = ("j_veh", "dt", "road", "w_v")

    def __init__(self, p: VehicleParams, dt: float):
        self.j_veh = p.j_veh_kgm2
        self.dt = dt
        self.road = RoadLoad(p.road)
        self.w_v = 0.0

    def reset(self, w: float) -> None:
        self.w_v = w

    def step(self, t_veh_hat: float) -> float:
        w = self.w_v
        k = self.dt / self.j_veh
        torque = self.road.torque
        d0 = t_veh_hat - torque(w)
        self.w_v = w + 0.5 * k * (d0 + t_veh_hat - torque(w + k * d0))
        return self.w_v
