"""Road load and the virtual vehicle (paper eq. 3, 4, 6), at the transmission output shaft.

    v = w R_w / R_diff,   T_drag(w) = (R_w / R_diff) F_road(v)
    physical:  F = m g (C_rr cos(theta) sgn~(v) + sin(theta)) + 1/2 rho C_d A v|v|
    coastdown: F = A sgn~(v) + B v + C v|v|
sgn~ is a smooth sign (tanh over standstill_speed_mps), so the rolling terms do not chatter at v = 0.
"""

from __future__ import annotations

import math

from ..config import CoastdownRoadLoad, VehicleConfig
from ..units import G


class RoadLoad:
    """F_road(v) as A sgn~(v) + B v + C v|v| + F_grade (physical terms reduce to the same form)."""

    __slots__ = ("a", "b", "c", "f_grade", "v_eps", "ratio")

    def __init__(self, veh: VehicleConfig):
        theta = math.atan(veh.grade_percent / 100.0)
        rl = veh.road_load
        if isinstance(rl, CoastdownRoadLoad):
            self.a, self.b, self.c = rl.si()
            self.f_grade = veh.mass_kg * G * math.sin(theta)
        else:
            self.a = veh.mass_kg * G * rl.crr * math.cos(theta)
            self.b = 0.0
            self.c = 0.5 * rl.air_density_kg_m3 * rl.cd_a_m2
            self.f_grade = veh.mass_kg * G * math.sin(theta)
        self.v_eps = veh.standstill_speed_mps
        self.ratio = veh.ratio_m_per_rad

    def force(self, v: float) -> float:
        return self.a * math.tanh(v / self.v_eps) + self.b * v + self.c * v * abs(v) + self.f_grade

    def torque(self, w: float) -> float:
        """T_drag at the shaft for shaft speed w [rad/s]."""
        r = self.ratio
        v = w * r
        return r * (self.a * math.tanh(v / self.v_eps) + self.b * v + self.c * v * abs(v) + self.f_grade)


class VirtualVehicle:
    """J_veh dw_v/dt = T̂_veh - T_drag(w_v), integrated with Heun's method at the loop rate."""

    __slots__ = ("j_veh", "dt", "road", "w_v")

    def __init__(self, veh: VehicleConfig, dt: float):
        self.j_veh = veh.j_veh_kgm2
        self.dt = dt
        self.road = RoadLoad(veh)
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
