"""Controller: the virtual-vehicle dyno controller of DSCC2014-6290, one step per loop tick.

Pure and deterministic: no I/O, no clock, no globals; the same inputs give the same outputs.
    step(w [rad/s], T_meas [N*m, raw from the cell], dP [Pa]) -> U (normalized displacement command)
Intermediate signals (t_veh_hat, w_v, t_ff, u_ff, u_fb, flags) stay readable for telemetry.
"""

from __future__ import annotations

import math

from ..config import Config
from .design import DesignError, FeedbackDesign, synthesize
from .feedback import Feedback
from .feedforward import Feedforward
from .kalman import ObserverParams, build_observer
from .vehicle import VirtualVehicle

FLAG_SAT_HIGH = 1
FLAG_SAT_LOW = 2
FLAG_RATE_LIMITED = 4
FLAG_NONFINITE = 8
FLAG_RECOVERING = 16  # the feedback is handed back a speed error built up during saturation (recovery)


def actuator_params(cfg: Config) -> tuple[float, float, float]:
    """(K [N*m per U], a [rad/s], b [N*m*s/rad]) the feedforward inverts."""
    ff = cfg.controller.feedforward
    j = cfg.rig.j_shaft_kgm2
    if ff.k_source == "rig":
        return cfg.rig.k_nm_per_u, cfg.rig.a_rad_s, cfg.rig.damping_nms_per_rad
    m = cfg.controller.feedback.model
    a, bj = (m.p1, m.p2) if m.p1 >= m.p2 else (m.p2, m.p1)
    return m.k * j / a, a, bj * j


class Controller:
    def __init__(self, cfg: Config, design: FeedbackDesign | None = None):
        c = cfg.controller
        self.dt = dt = cfg.loop.dt_s
        self.design = design or synthesize(cfg)
        if not self.design.checks["discrete"]["stable"]:
            raise DesignError(
                f"the feedback design gives an unstable discrete closed loop (max |z| = "
                f"{self.design.checks['discrete']['max_pole_radius']:.4f}); see `vvdyno-rt design`")
        self.observer = build_observer(ObserverParams.from_config(cfg))  # i11: kalman.py (or eq. 14's TorqueObserver)
        self.vehicle = VirtualVehicle(cfg.vehicle, dt)
        k, a, b = actuator_params(cfg)
        self.k_nm_per_u, self.a_rad_s, self.b_damping = k, a, b
        self.ff = Feedforward(
            j_shaft=cfg.rig.j_shaft_kgm2,
            j_veh=cfg.vehicle.j_veh_kgm2,
            k_nm_per_u=k,
            a_rad_s=a,
            damping=b,
            lambda_rad_s=c.feedforward.lambda_rad_s,
            dt=dt,
            dp_nominal_pa=cfg.rig.dp_nominal_pa,
            damping_compensation=c.feedforward.damping_compensation,
            pressure_compensation=c.feedforward.pressure_compensation,
            enabled=c.feedforward.enabled,
            inversion=c.feedforward.inversion,
            u_limits=(c.limits.u_min, c.limits.u_max),
        )
        self.fb = Feedback(self.design, anti_windup=c.feedback.anti_windup)
        # saturation recovery: while U is clamped the feedback does not see the error grow further into the
        # clamp; the offset rec_delta takes that growth and, once U is free, hands it back (decay per tick, at
        # most rec_step per tick unless the error is large: then |rec_delta| dt / recovery_max_tau_s)
        f = c.feedback
        self.rec_on = f.recovery_tau_s > 0.0
        self.rec_keep = math.exp(-dt / f.recovery_tau_s) if self.rec_on else 0.0
        self.rec_step = (f.recovery_torque_nm * dt / cfg.rig.j_shaft_kgm2) if f.recovery_torque_nm else math.inf
        self.rec_slow = dt / f.recovery_max_tau_s
        self.rec_delta = 0.0
        self.rec_hold: float | None = None
        self.rec_dir = 0  # which clamp the hold belongs to (FLAG_SAT_HIGH / FLAG_SAT_LOW)
        self.prediction_s = c.feedforward.prediction_s if c.observer.order == 3 else 0.0
        # adaptive feedforward scale, one per quadrant: [0] pumping (U_ff * w < 0), [1] motoring
        self.adapt_gain = c.feedforward.adapt_rate_per_s * dt
        self.adapt_lo, self.adapt_hi = c.feedforward.adapt_limits
        self.theta = [1.0, 1.0]
        lim = c.limits
        self.u_min, self.u_max, self.safe_u = lim.u_min, lim.u_max, lim.safe_u
        self.du_max = lim.u_rate_per_s * dt if lim.u_rate_per_s else math.inf
        self.t_sign = float(c.sensors.torque_sign)
        self.t_offset = c.sensors.torque_offset_nm
        # telemetry
        self.t_veh_hat = self.w_v = self.t_ff = self.u_ff = self.u_fb = 0.0
        self.u = self.safe_u
        self.flags = 0

    def reset(self, w: float, t_meas_raw: float, dp_pa: float, u_now: float | None = None,
              resume: bool = False) -> None:
        """Bumpless start: w_v = w, observer at (w, T_meas); the inversion starts from the swashplate at u_now (the
        safe command unless given), the Tustin filter at its steady state. resume: after a loop gap of a few
        periods the swashplate is where the inversion's model has it (the drive held or had just dropped the
        last command), and the learned torque gains stay (the rig did not change)."""
        t_meas = self.t_sign * t_meas_raw - self.t_offset
        self.observer.reset(w, t_meas)
        self.vehicle.reset(w)
        if resume and u_now is None:
            u_now = getattr(self.ff.inv, "x", None)  # the model inversion's swashplate (None: Tustin, steady state)
        self.u = self.safe_u if u_now is None else u_now
        self.ff.reset(t_meas, self.vehicle.road.torque(w), w, dp_pa, x_now=self.u)
        self.fb.reset(w)
        self.rec_delta = 0.0
        self.rec_hold = None
        if not resume:
            self.theta = [1.0, 1.0]
        self.t_veh_hat, self.w_v = t_meas, w
        self.flags = 0

    def step(self, w: float, t_meas_raw: float, dp_pa: float) -> float:
        if not (math.isfinite(w) and math.isfinite(t_meas_raw) and math.isfinite(dp_pa)):
            self.flags = FLAG_NONFINITE
            self.u = self.safe_u
            return self.u
        t_meas = self.t_sign * t_meas_raw - self.t_offset
        obs = self.observer
        t_hat = obs.step(t_meas, w)
        w_v = self.vehicle.step(t_hat)
        t_use = obs.t_ff + self.prediction_s * obs.t_rate if self.prediction_s else obs.t_ff  # i11: the feedforward's estimate
        u_ff = self.ff.step(t_use, self.vehicle.road.torque(w_v), w_v, dp_pa)
        fb = self.fb
        e = w_v - obs.w_fb  # i11: the speed the feedback sees (the observer's low-pass on w, if any)
        flags = 0
        if self.rec_on:
            sat = self.flags & (FLAG_SAT_HIGH | FLAG_SAT_LOW)
            if sat:  # clamped last tick: the feedback does not see the error grow further into the clamp
                if self.rec_hold is None or sat != self.rec_dir:  # a new clamp (or the other one): hold from here
                    self.rec_hold = e + self.rec_delta
                    self.rec_dir = sat
                hold = self.rec_hold
                # at the upper clamp a larger e would only push U further up: held there; a smaller (or reversed)
                # error goes through, so the feedback can always leave the clamp (no latch)
                e_fb = (e if e < hold else hold) if sat & FLAG_SAT_HIGH else (e if e > hold else hold)
                self.rec_delta = e_fb - e
            else:
                self.rec_hold = None  # the next clamp holds from its own onset
            if not sat and self.rec_delta != 0.0:
                d = self.rec_delta * (1.0 - self.rec_keep)
                # at most recovery_torque_nm -- unless that would take longer than recovery_max_tau_s
                st = self.rec_step
                big = abs(self.rec_delta) * self.rec_slow
                if big > st:
                    st = big
                d = st if d > st else -st if d < -st else d
                self.rec_delta = 0.0 if abs(self.rec_delta - d) < 1e-4 else self.rec_delta - d  # rad/s: done
            if self.rec_delta != 0.0:
                flags = FLAG_RECOVERING
                e += self.rec_delta
        u_fb = fb.step(e, w)
        if self.adapt_gain:
            q = 0 if u_ff * w < 0.0 else 1
            th = self.theta[q]
            u_ff *= th
            # normalized gradient step towards th' with th' U_ff0 = th U_ff0 + u_fb
            th += self.adapt_gain * u_fb * u_ff / (u_ff * u_ff + 1e-4)
            self.theta[q] = self.adapt_lo if th < self.adapt_lo else self.adapt_hi if th > self.adapt_hi else th
        u = u_ff + u_fb
        if u > self.u_max:
            u = self.u_max
            flags |= FLAG_SAT_HIGH
            fb.saturated(1.0)
        elif u < self.u_min:
            u = self.u_min
            flags |= FLAG_SAT_LOW
            fb.saturated(-1.0)
        du = u - self.u
        if du > self.du_max:
            u = self.u + self.du_max
            flags |= FLAG_RATE_LIMITED
        elif du < -self.du_max:
            u = self.u - self.du_max
            flags |= FLAG_RATE_LIMITED
        if not math.isfinite(u):
            u = self.safe_u
            flags |= FLAG_NONFINITE
        self.t_veh_hat, self.w_v, self.t_ff, self.u_ff, self.u_fb = t_hat, w_v, self.ff.t_ff, u_ff, u_fb
        self.u = u
        self.flags = flags
        return u
