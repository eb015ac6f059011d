"""Torque cell and speed encoder: T_meas = (J_dyno/J_shaft) T_veh - (J_trans/J_shaft) T_dyno (docs/physics.md#sign-conventions) on a rigid
shaft, the shaft's twist torque on a compliant one (shaft.py), with sign, offset, Gaussian noise, resolution and a transport delay of N samples."""

from __future__ import annotations

import random
from collections import deque

from vvdyno_rt.config import PlantTorqueCell
from vvdyno_rt.units import RPM_RAD_S


class TorqueCell:
    __slots__ = ("cd", "ct", "sign", "offset", "noise", "res", "wres", "rng", "buf")

    def __init__(self, cfg: PlantTorqueCell, j_dyno: float, j_trans: float, rng: random.Random):
        j = j_dyno + j_trans
        self.cd = j_dyno / j
        self.ct = j_trans / j
        self.sign = float(cfg.sign)
        self.offset = cfg.offset_nm
        self.noise = cfg.noise_std_nm
        self.res = cfg.resolution_nm
        self.wres = cfg.speed_resolution_rpm * RPM_RAD_S
        self.rng = rng
        self.buf: deque[tuple[float, float]] = deque(maxlen=cfg.delay_samples + 1)

    @staticmethod
    def quantize(x: float, q: float) -> float:
        return round(x / q) * q if q > 0.0 else x

    def sample(self, w: float, t_veh: float, t_dyno: float) -> tuple[float, float]:
        """Push the true state now (rigid shaft); return (speed, torque) as the cell reports it (delayed)."""
        return self.sample_torque(w, self.cd * t_veh - self.ct * t_dyno)

    def sample_torque(self, w: float, t: float) -> tuple[float, float]:
        """The same for a true shaft torque t at the cell (a compliant shaft's twist torque)."""
        if self.noise:
            t += self.rng.gauss(0.0, self.noise)
        t = self.sign * t + self.offset
        res, wres = self.res, self.wres
        t = round(t / res) * res if res > 0.0 else t
        wq = round(w / wres) * wres if wres > 0.0 else w
        buf = self.buf
        buf.append((wq, t))
        return buf[0]
