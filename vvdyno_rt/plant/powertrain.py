"""The vehicle under test seen at the transmission output: torque follows the demand with a first-order lag, within limits."""

import math


class Powertrain:
    __slots__ = ("phi", "limit", "t_veh")

    def __init__(self, time_constant_s: float, torque_limit_nm: float, dt: float):
        self.phi = 1.0 - math.exp(-dt / time_constant_s)
        self.limit = torque_limit_nm
        self.t_veh = 0.0

    def step(self, demand: float) -> float:
        lim = self.limit
        d = lim if demand > lim else -lim if demand < -lim else demand
        self.t_veh += self.phi * (d - self.t_veh)
        return self.t_veh
