"""Plant: the emulator's truth model, stepped once per control period.

    measure()  -> (w, T_meas, dP) as the sensors report them (resolution, noise, delay)
    step(u)    -> advance one period with the dyno command u held (zero-order hold)
The drive's own watchdog (U -> 0 when commands stop) lives in the emulator process, not here.

Optional features of a real rig, each off by default (the default plant is the rigid eq. 1 shaft, the exact dP
every step, no slew limit):
  shaft.resonance_hz          a torsionally compliant shaft (shaft.CompliantShaft); the cell measures its twist torque,
                              the encoder and the virtual driver the dyno side's speed, the truth `w` is the vehicle
                              side's (the motion the vehicle makes, which the truth metrics judge)
  actuator.slew_rate_max_per_s  the swashplate's slew-rate limit (actuator.py)
  pressure.sensor_rate_hz / sensor_noise_std_psi  the dP the drive reports: sampled every round(1/(rate dt)) steps
                              (100 Hz = DynoStatus's rate at 1 kHz, the emulator sends that value) and held, with
                              Gaussian noise from its own stream seeded by the plant's seed (the torque cell's noise
                              sequence is the same with the sensor on or off)
"""

from __future__ import annotations

import random

from vvdyno_rt.config import PlantConfig, VehicleConfig
from vvdyno_rt.cycles import Cycle, load_cycle
from vvdyno_rt.units import PSI_PA
from vvdyno_rt.plant.actuator import Actuator
from vvdyno_rt.plant.driver import Driver
from vvdyno_rt.plant.powertrain import Powertrain
from vvdyno_rt.plant.shaft import CompliantShaft, Shaft
from vvdyno_rt.plant.torque_cell import TorqueCell


class Plant:
    def __init__(self, pc: PlantConfig, vehicle: VehicleConfig, dt: float, cycle: Cycle | None = None):
        self.dt = dt
        self.cfg = pc
        self.vehicle = pc.vehicle or vehicle
        d = pc.driver
        self.cycle = cycle or load_cycle(d.cycle, d.speed_scale, d.min_speed_mps)
        self.rng = random.Random(pc.seed)
        ratio = self.vehicle.ratio_m_per_rad
        sc = pc.shaft
        w0 = self.cycle.speed_at(0.0) / ratio
        self.compliant = sc.resonance_hz is not None
        if self.compliant:
            self.shaft = CompliantShaft(sc.j_dyno_kgm2, sc.j_trans_kgm2, sc.resonance_hz, sc.resonance_damping_ratio, dt, w0)
        else:
            self.shaft = Shaft(sc.j_dyno_kgm2, sc.j_trans_kgm2, w0)
        self.actuator = Actuator(pc.actuator, pc.pressure, pc.shaft, dt)
        self.cell = TorqueCell(pc.torque_cell, pc.shaft.j_dyno_kgm2, pc.shaft.j_trans_kgm2, self.rng)
        self.powertrain = Powertrain(pc.powertrain.time_constant_s, pc.powertrain.torque_limit_nm, dt)
        self.driver = Driver(d, self.cycle, ratio, pc.powertrain.torque_limit_nm)
        self.t = 0.0
        self.k = 0
        self.t_veh = 0.0
        self.t_dyno = self.actuator.torque(self.shaft.w)
        if self.compliant:
            self.shaft.settle(self.t_veh, self.t_dyno)  # static twist, no ringing at start
            self.meas = self.cell.sample_torque(self.shaft.w_dyno, self.shaft.torque)
        else:
            self.meas = self.cell.sample(self.shaft.w, self.t_veh, self.t_dyno)
        # the reported dP (pressure.sensor_*): None = the exact dP every step
        pr = pc.pressure
        self.dp_sampled = pr.sensor_rate_hz is not None or pr.sensor_noise_std_psi > 0.0
        self.dp_every = max(1, round(1.0 / (pr.sensor_rate_hz * dt))) if pr.sensor_rate_hz is not None else 1
        self.dp_noise = pr.sensor_noise_std_psi * PSI_PA
        self.rng_dp = random.Random(f"vvdyno-plant-dp-sensor:{pc.seed}") if self.dp_noise > 0.0 else None
        self.dp_meas = self.actuator.dp
        if self.dp_sampled:
            self._sample_dp()

    def _sample_dp(self) -> None:
        dp = self.actuator.dp
        if self.rng_dp is not None:
            dp += self.rng_dp.gauss(0.0, self.dp_noise)
        self.dp_meas = dp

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
        return w, t, self.dp_meas if self.dp_sampled else self.actuator.dp

    def step(self, u: float) -> None:
        dt = self.dt
        shaft = self.shaft
        act = self.actuator
        w = shaft.w
        if self.compliant:
            # the driver reads the test cell's speed (the dyno side): its PI through the powertrain lag on the vehicle
            # side's speed would be a spring of ~kp ratio^2 / tau = 170 N*m/rad on J_trans, stiffer than a 12 Hz shaft
            t_veh = self.powertrain.step(self.driver.demand(self.t, shaft.w_dyno, dt))
        else:
            t_veh = self.powertrain.step(self.driver.demand(self.t, w, dt))
        t_dyno = self.t_dyno  # the dyno torque at w with the displacement of the last step
        if self.compliant:
            act.step(u, shaft.w_dyno)
            shaft.step(t_veh, t_dyno, dt)
            self.k += 1
            self.t = self.k * dt
            self.t_veh = t_veh
            self.t_dyno = act.torque(shaft.w_dyno)
            self.meas = self.cell.sample_torque(shaft.w_dyno, shaft.torque)
        else:
            act.step(u, w)
            shaft.step(t_veh, t_dyno, dt)
            self.k += 1
            self.t = self.k * dt
            self.t_veh = t_veh
            self.t_dyno = act.torque(shaft.w)
            self.meas = self.cell.sample(shaft.w, t_veh, self.t_dyno)
        if self.dp_sampled and self.k % self.dp_every == 0:
            self._sample_dp()
