"""Feedforward torque (paper eq. 15) and causal actuator inversion (eq. 16).

    T_ff  = -(J_shaft / J_veh) T_drag(w_v) - ((J_veh - J_shaft) / J_veh) T̂_veh
    D_cmd = (T_ff [+ b w_v]) / K [* dP_nom / dP_meas]          damping / pressure compensation switchable
    U_ff  = lambda / (s + lambda) * (s + a) / a * D_cmd        Tustin (eq. 16), or through a swashplate model
                                                                that knows the command limits (ModelInversion)
"""

from __future__ import annotations

import math


def k_at_pressure(k: float, dp_pa: float, dp_nominal_pa: float) -> float:
    """K at the measured dP (the torque per U scales with dP); a dP below 10 % of nominal is not trusted: K as is."""
    return k * dp_pa / dp_nominal_pa if dp_pa > 0.1 * dp_nominal_pa else k


class ActuatorInversion:
    """F(s) = (lambda/a) (s + a) / (s + lambda), DC gain 1, discretized by Tustin."""

    __slots__ = ("b0", "b1", "a1", "x1", "y1")

    def __init__(self, a: float, lam: float, dt: float):
        kt = 2.0 / dt
        g = lam / a
        den = kt + lam
        self.b0 = g * (kt + a) / den
        self.b1 = g * (a - kt) / den
        self.a1 = (lam - kt) / den
        self.x1 = 0.0
        self.y1 = 0.0

    def reset(self, d: float) -> None:
        self.x1 = d
        self.y1 = d

    def step(self, x: float) -> float:
        y = self.b0 * x + self.b1 * self.x1 - self.a1 * self.y1
        self.x1 = x
        self.y1 = y
        return y


class ModelInversion:
    """The inversion through a model of the swashplate, x_m[k+1] = x_m + (1 - e^(-a dt)) (clamp(U) - x_m).

    U = x_m + g (D - x_m), g = (1 - e^(-lambda dt)) / (1 - e^(-a dt)), makes x_m follow D through an exact
    first-order lag at lambda when U is inside its limits: the transfer lambda/(s + lambda) (s + a)/a of eq. 16,
    discretized exactly instead of by Tustin. When U is clamped, x_m moves only as fast as the clamped command
    moves the real swashplate, so U stays at its limit until the model has arrived: the fastest torque step the
    rig can make (eq. 16's filter lets its overdrive die with lambda, whatever the swashplate did)."""

    __slots__ = ("ea", "gl", "lo", "hi", "x")

    def __init__(self, a: float, lam: float, dt: float, lo: float, hi: float):
        self.ea = 1.0 - math.exp(-a * dt)
        self.gl = (1.0 - math.exp(-lam * dt)) / self.ea
        self.lo, self.hi = lo, hi
        self.x = 0.0

    def reset(self, d: float) -> None:
        self.x = d

    def step(self, d: float) -> float:
        x = self.x
        u = x + (d - x) * self.gl
        uc = self.lo if u < self.lo else self.hi if u > self.hi else u
        self.x = x + self.ea * (uc - x)
        return u


class Feedforward:
    __slots__ = ("c_drag", "c_veh", "k", "b", "dp_nom", "pressure_comp", "enabled", "inv", "t_ff", "d_cmd")

    def __init__(
        self,
        *,
        j_shaft: float,
        j_veh: float,
        k_nm_per_u: float,
        a_rad_s: float,
        damping: float,
        lambda_rad_s: float,
        dt: float,
        dp_nominal_pa: float,
        damping_compensation: bool,
        pressure_compensation: bool,
        enabled: bool = True,
        inversion: str = "tustin",
        u_limits: tuple[float, float] = (-1.0, 1.0),
    ):
        self.c_drag = j_shaft / j_veh
        self.c_veh = (j_veh - j_shaft) / j_veh
        self.k = k_nm_per_u
        self.b = damping if damping_compensation else 0.0
        self.dp_nom = dp_nominal_pa
        self.pressure_comp = pressure_compensation
        self.enabled = enabled
        self.inv = (ModelInversion(a_rad_s, lambda_rad_s, dt, *u_limits) if inversion == "model"
                    else ActuatorInversion(a_rad_s, lambda_rad_s, dt))
        self.t_ff = 0.0
        self.d_cmd = 0.0

    def torque(self, t_veh_hat: float, t_drag_wv: float) -> float:
        return -self.c_drag * t_drag_wv - self.c_veh * t_veh_hat

    def displacement(self, t_ff: float, w_v: float, dp_pa: float) -> float:
        k = k_at_pressure(self.k, dp_pa, self.dp_nom) if self.pressure_comp else self.k
        return (t_ff + self.b * w_v) / k

    def reset(self, t_veh_hat: float, t_drag_wv: float, w_v: float, dp_pa: float, x_now: float | None = None) -> None:
        """x_now: where the swashplate is (the command it has been given); the model inversion starts from it
        and moves it to D as fast as the limits allow. The Tustin filter starts at its steady state on D."""
        self.t_ff = self.torque(t_veh_hat, t_drag_wv)
        self.d_cmd = self.displacement(self.t_ff, w_v, dp_pa) if self.enabled else 0.0
        if isinstance(self.inv, ModelInversion) and x_now is not None:
            self.inv.reset(x_now)
        else:
            self.inv.reset(self.d_cmd)

    def step(self, t_veh_hat: float, t_drag_wv: float, w_v: float, dp_pa: float) -> float:
        if not self.enabled:
            self.t_ff = 0.0
            return 0.0
        t_ff = -self.c_drag * t_drag_wv - self.c_veh * t_veh_hat
        self.t_ff = t_ff
        k = k_at_pressure(self.k, dp_pa, self.dp_nom) if self.pressure_comp else self.k
        d = (t_ff + self.b * w_v) / k
        self.d_cmd = d
        return self.inv.step(d)
