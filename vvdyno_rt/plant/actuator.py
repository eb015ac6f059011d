"""Hydrostatic pump/motor (eq. 9): T_dyno = -b w + K(dP, mode) D,  dD/dt = a (U - D),  U in [u_min, u_max].

With actuator.slew_rate_max_per_s the swashplate's servo also has a slew-rate limit, |dD/dt| <= R on the actual
displacement: each step's change is the first-order lag's (exact ZOH), clipped to +-R dt.

K = eta dP D_max / (2 pi) with an efficiency that differs pumping (dyno absorbing) and motoring; dP is pulled
to nominal by the power unit and moves with the energy the accumulator takes or gives, within its band.
"""

from __future__ import annotations

import math

from vvdyno_rt.config import PlantActuator, PlantPressure, PlantShaft
from vvdyno_rt.units import PSI_PA


class Actuator:
    __slots__ = ("b", "phi", "kd", "eta_p", "eta_m", "u_min", "u_max", "d", "dp", "dp_nom", "dp_min", "dp_max", "hpu", "acc", "t_dyno",
                 "slew")

    def __init__(self, act: PlantActuator, pres: PlantPressure, shaft: PlantShaft, dt: float):
        self.b = shaft.damping_nms_per_rad
        self.phi = 1.0 - math.exp(-dt / act.swash_time_constant_s)  # exact ZOH of the swashplate lag
        self.kd = act.displacement_max_cc_per_rev * 1e-6 / (2 * math.pi)  # torque per Pa per unit D
        self.eta_p = act.efficiency_pumping
        self.eta_m = act.efficiency_motoring
        self.u_min, self.u_max = act.u_min, act.u_max
        self.d = 0.0
        self.dp_nom = pres.nominal_psi * PSI_PA
        self.dp_min = pres.min_psi * PSI_PA
        self.dp_max = pres.max_psi * PSI_PA
        self.dp = self.dp_nom
        self.hpu = dt / pres.hpu_time_constant_s
        self.acc = pres.accumulator_psi_per_kj * PSI_PA / 1000.0 * dt  # Pa per W per step
        self.t_dyno = 0.0
        self.slew = act.slew_rate_max_per_s * dt if act.slew_rate_max_per_s is not None else None  # max |dD| a step

    def torque(self, w: float) -> float:
        t_hyd = self.dp * self.kd * self.d
        eta = self.eta_p if t_hyd * w < 0.0 else self.eta_m
        self.t_dyno = -self.b * w + eta * t_hyd
        return self.t_dyno

    def step(self, u: float, w: float) -> None:
        if u > self.u_max:
            u = self.u_max
        elif u < self.u_min:
            u = self.u_min
        if self.slew is None:
            self.d += self.phi * (u - self.d)
        else:
            dd, s = self.phi * (u - self.d), self.slew
            self.d += s if dd > s else -s if dd < -s else dd
        p_abs = -(self.t_dyno + self.b * w) * w  # hydraulic power into the accumulator [W]
        dp = self.dp + self.hpu * (self.dp_nom - self.dp) + self.acc * p_abs
        self.dp = self.dp_min if dp < self.dp_min else self.dp_max if dp > self.dp_max else dp
