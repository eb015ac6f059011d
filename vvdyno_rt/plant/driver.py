"""PI virtual driver on the drive-cycle speed (paper Fig. 7): it sees the shaft speed as vehicle speed and
asks the powertrain for torque, looking `preview_s` ahead on the trace as a driver on a dyno does."""

from __future__ import annotations

from vvdyno_rt.config import PlantDriver
from vvdyno_rt.cycles import Cycle


class Driver:
    __slots__ = ("cycle", "kp", "ki", "preview", "ratio", "limit", "integ", "v_ref")

    def __init__(self, cfg: PlantDriver, cycle: Cycle, ratio_m_per_rad: float, torque_limit_nm: float):
        self.cycle = cycle
        self.kp = cfg.kp_n_per_mps
        self.ki = cfg.ki_n_per_m
        self.preview = cfg.preview_s
        self.ratio = ratio_m_per_rad
        self.limit = torque_limit_nm
        self.integ = 0.0
        self.v_ref = cycle.speed_at(0.0)

    def demand(self, t: float, w: float, dt: float) -> float:
        """Torque demand at the shaft [N*m] for shaft speed w at time t."""
        self.v_ref = self.cycle.speed_at(t)
        e = self.cycle.speed_at(t + self.preview) - w * self.ratio
        force = self.kp * e + self.ki * self.integ
        torque = force * self.ratio
        # anti-windup: integrate only while the powertrain is not at its limit in the same direction
        if not ((torque >= self.limit and e > 0) or (torque <= -self.limit and e < 0)):
            self.integ += e * dt
        return torque


class ProfileDriver:
    """Replaces the PI driver with a torque profile (verification procedures): demand(t, w, dt) = profile(t, w)."""

    __slots__ = ("profile", "cycle", "v_ref")

    def __init__(self, profile, driver):
        self.profile = profile
        self.cycle = driver.cycle
        self.v_ref = driver.v_ref

    def demand(self, t: float, w: float, dt: float) -> float:
        self.v_ref = self.cycle.speed_at(t)
        return self.profile(t, w)
