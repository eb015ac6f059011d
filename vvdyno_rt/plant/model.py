"""Plant: the emulator's truth model, stepped once per control period.

    measure()  -> (w, T_meas, dP) as the sensors report them (resolution, noise, delay)
    step(u)    -> advance one period with the dyno command u held (zero-order hold)
The drive's own watchdog (U -> 0 when commands stop) lives in the emulator process, not here.
"""

from __future__ import annotations

import random

from ..config import PlantConfig, VehicleConfig
from ..cycles import Cycle, load_cycle
from .actuator import Actuator
from .driver import Driver
from .powertrain import Powertrain
from .shaft import Shaft
from .torque_cell import TorqueCell


class Plant:
    def __init__(self, pc: PlantConfig, vehicle: VehicleConfig, dt: float, cycle: Cycle | None = None):
        self.dt = dt
        self.cfg = pc
        self.vehicle = pc.vehicle or vehicle
        d = pc.driver
        self.cycle = cycle or load_cycle(d.cycle, d.speed_scale, d.min_speed_mps)
        self.rng = random.Random(pc.seed)
        ratio = self.vehicle.ratio_m_per_rad
        self.shaft = Shaft(pc.shaft.j_dyno_kgm2, pc.shaft.j_trans_kgm2, self.cycle.speed_at(0.0) / ratio)
        self.actuator = Actuator(pc.actuator, pc.pressure, pc.shaft, dt)
        self.cell = TorqueCell(pc.torque_cell, pc.shaft.j_dyno_kgm2, pc.shaft.j_trans_kgm2, self.rng)
        self.powertrain = Powertrain(pc.powertrain.time_constant_s, pc.powertrain.torque_limit_nm, dt)
        self.driver = Driver(d, self.cycle, ratio, pc.powertrain.torque_limit_nm)
        self.t = 0.0
        self.k = 0
        self.t_veh = 0.0
        self.t_dyno = self.actuator.torque(self.shaft.w)
        self.meas = self.cell.sample(self.shaft.w, self.t_veh, self.t_dyno)

    @property
    def w(self) -> float:
        return self.shaft.w

    @property
    def dp(self) -> float:
        return self.actuator.dp

    @property
    def v_cycle(self) -> float:
        return self.driver.v_ref

    def measure(self) -> tuple[float, float, float]:
        w, t = self.meas
        return w, t, self.actuator.dp

    def step(self, u: float) -> None:
        dt = self.dt
        shaft = self.shaft
        act = self.actuator
        w = shaft.w
        t_veh = self.powertrain.step(self.driver.demand(self.t, w, dt))
        t_dyno = self.t_dyno  # the dyno torque at w with the displacement of the last step
        act.step(u, w)
        shaft.step(t_veh, t_dyno, dt)
        self.k += 1
        self.t = self.k * dt
        self.t_veh = t_veh
        self.t_dyno = act.torque(shaft.w)
        self.meas = self.cell.sample(shaft.w, t_veh, self.t_dyno)
