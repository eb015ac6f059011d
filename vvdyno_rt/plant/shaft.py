"""The vehicle-dyno shaft.

Shaft           rigid (eq. 1): J_shaft dw/dt = T_veh + T_dyno, J_shaft = J_trans + J_dyno.
CompliantShaft  torsionally compliant (shaft.resonance_hz): the transmission side J_trans and the dyno side J_dyno
                joined by a spring k and a damper c (on the twist rate), the torque cell measuring the shaft torque
                T_s = k theta + c (w_t - w_d) between them (positive when the vehicle drives the dyno, docs/physics.md#sign-conventions):
                    J_trans dw_t/dt = T_veh - T_s,   J_dyno dw_d/dt = T_s + T_dyno,   dtheta/dt = w_t - w_d.
                The mode rings at f_n = sqrt(k / J_eff) / 2 pi, J_eff = J_trans J_dyno / J_shaft, with damping ratio
                zeta = c / (2 J_eff w_n): k and c are derived from f_n and zeta. Discretized exactly for torques held
                over the step (zero-order hold): the common mode is an integrator, the twist a damped oscillator whose
                transition over dt is the closed-form solution, so a 50 Hz mode at 1 ms neither grows nor loses
                energy beyond its physical damping.

Both have `w` the vehicle (transmission) side's speed, what the driver sees and the truth metrics use, and `w_dyno`
the dyno side's, which the dyno's damping, its hydraulic power and the speed encoder see (rigid: the same).
"""

from __future__ import annotations

import math


class Shaft:
    __slots__ = ("j_dyno", "j_trans", "j", "w")

    def __init__(self, j_dyno: float, j_trans: float, w0: float = 0.0):
        self.j_dyno = j_dyno
        self.j_trans = j_trans
        self.j = j_dyno + j_trans
        self.w = w0

    @property
    def w_dyno(self) -> float:
        return self.w

    def step(self, t_veh: float, t_dyno: float, dt: float) -> float:
        self.w += dt * (t_veh + t_dyno) / self.j
        return self.w


class CompliantShaft:
    __slots__ = ("j_dyno", "j_trans", "j", "j_eff", "wn", "zeta", "k", "c", "dt", "w_cm", "theta", "r",
                 "w", "w_dyno", "a11", "a12", "a21", "a22", "ft", "fd")

    def __init__(self, j_dyno: float, j_trans: float, resonance_hz: float, damping_ratio: float, dt: float,
                 w0: float = 0.0):
        if not 0.0 <= damping_ratio < 1.0:
            raise ValueError("the shaft's damping ratio must be in [0, 1) (an oscillating mode)")
        self.j_dyno = j_dyno
        self.j_trans = j_trans
        self.j = j = j_dyno + j_trans
        self.j_eff = j_eff = j_trans * j_dyno / j
        self.wn = wn = 2.0 * math.pi * resonance_hz
        self.zeta = zeta = damping_ratio
        self.k = wn * wn * j_eff  # [N*m/rad]
        self.c = 2.0 * zeta * wn * j_eff  # [N*m*s/rad]
        self.dt = dt
        # the twist's transition over dt (deviation y = theta - theta_eq and its rate r), closed form
        sigma = zeta * wn
        wd = wn * math.sqrt(1.0 - zeta * zeta)
        e = math.exp(-sigma * dt)
        cs, sn = math.cos(wd * dt), math.sin(wd * dt)
        self.a11 = e * (cs + sigma / wd * sn)
        self.a12 = e * sn / wd
        self.a21 = -e * wn * wn / wd * sn
        self.a22 = e * (cs - sigma / wd * sn)
        self.ft = 1.0 / j_trans  # twist acceleration per N*m of T_veh ...
        self.fd = -1.0 / j_dyno  # ... and of T_dyno
        self.w_cm = w0  # common-mode (centre of inertia) speed
        self.theta = 0.0  # twist theta_t - theta_d [rad]
        self.r = 0.0  # twist rate w_t - w_d [rad/s]
        self.w = w0
        self.w_dyno = w0

    def settle(self, t_veh: float, t_dyno: float) -> None:
        """Put the twist at its static deflection for these torques, at rest (no ringing at start)."""
        self.theta = (self.ft * t_veh + self.fd * t_dyno) / (self.wn * self.wn)
        self.r = 0.0
        self._sides()

    @property
    def torque(self) -> float:
        """The shaft torque between the two inertias (what the torque cell measures) [N*m]."""
        return self.k * self.theta + self.c * self.r

    def energy(self) -> float:
        """The twist mode's energy: spring + the relative motion's kinetic energy [J]."""
        return 0.5 * self.k * self.theta * self.theta + 0.5 * self.j_eff * self.r * self.r

    def _sides(self) -> None:
        j = self.j
        self.w = self.w_cm + (self.j_dyno / j) * self.r
        self.w_dyno = self.w_cm - (self.j_trans / j) * self.r

    def step(self, t_veh: float, t_dyno: float, dt: float) -> float:
        if dt != self.dt:
            raise ValueError("CompliantShaft is discretized for one step length")
        self.w_cm += dt * (t_veh + t_dyno) / self.j  # internal torques cancel in the common mode
        th_eq = (self.ft * t_veh + self.fd * t_dyno) / (self.wn * self.wn)
        y, r = self.theta - th_eq, self.r
        self.theta = th_eq + self.a11 * y + self.a12 * r
        self.r = self.a21 * y + self.a22 * r
        self._sides()
        return self.w
