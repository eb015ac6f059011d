"""Controller: the virtual-vehicle dyno controller of DSCC2014-6290, one step per loop tick.

Pure and deterministic: no I/O, no clock, no globals; the same inputs give the same outputs. Built from plain
parameters (control/params.py; ``Controller.from_config`` adapts a Config), importable with numpy alone.
    step(w [rad/s], T_meas [N*m, raw from the cell], dP [Pa]) -> Step(u, w_v, t_veh_hat, t_ff, u_ff, u_fb, flags)
One step reads: observer -> virtual vehicle -> feedforward -> saturation recovery -> feedback -> adaptive
gain -> limits. The dP read is low-passed (sensors.dp_filter_rad_s). With sensors.speed_estimator interval
(interval_speed.py) the feedback's speed is the shaft's physics held inside the encoder's rounding interval instead
of the (low-passed) reading. With a resonance guard (ringing.py), a fast eq. 14 observer runs alongside and, once the
cell's ringing has tripped the guard, the feedforward takes its torque and a faster inversion (blended in), and an
interval estimator's speed gives way to the low-passed reading.
"""

from __future__ import annotations

import math
from typing import NamedTuple

from vvdyno_rt.flags import (FLAG_NONFINITE, FLAG_RATE_LIMITED, FLAG_RECOVERING, FLAG_RESONANCE_FALLBACK,  # noqa: F401
                     FLAG_SAT_HIGH, FLAG_SAT_LOW, SATURATED)
from vvdyno_rt.control.adaptive import AdaptiveGain
from vvdyno_rt.control.design import DesignError, FeedbackDesign, synthesize
from vvdyno_rt.control.feedback import Feedback
from vvdyno_rt.control.feedforward import ActuatorInversion, Feedforward, ModelInversion
from vvdyno_rt.control.interval_speed import IntervalSpeed
from vvdyno_rt.control.kalman import build_observer, speed_filter_gain
from vvdyno_rt.control.observer import TorqueObserver
from vvdyno_rt.control.params import ControllerParams
from vvdyno_rt.control.recovery import SaturationRecovery
from vvdyno_rt.control.ringing import ResonanceGuard
from vvdyno_rt.control.vehicle import VirtualVehicle


class Step(NamedTuple):
    """One controller step's outputs: the command and the signals telemetry records."""

    u: float  # the command (normalized displacement)
    w_v: float  # the virtual vehicle's speed [rad/s]
    t_veh_hat: float  # the observer's vehicle torque [N*m]
    t_ff: float  # the feedforward torque [N*m]
    u_ff: float
    u_fb: float
    flags: int  # FLAG_* (vvdyno_rt.flags)


_new = tuple.__new__


class Controller:
    def __init__(self, p: ControllerParams, design: FeedbackDesign | None = None):
        self.params = p
        self.dt = dt = p.dt_s
        self.design = design or synthesize(p.feedback, dt)
        if not self.design.checks["discrete"]["stable"]:
            raise DesignError(
                f"the feedback design gives an unstable discrete closed loop (max |z| = "
                f"{self.design.checks['discrete']['max_pole_radius']:.4f}); see `vvdyno-rt design`")
        o, ff, fb, lim = p.observer, p.feedforward, p.feedback, p.limits
        self.observer = build_observer(o)  # eq. 14's pole-placed observer, or the noise-aware one (kalman.py)
        self.vehicle = VirtualVehicle(p.vehicle, dt)
        self.k_nm_per_u, self.a_rad_s, self.b_damping = ff.k_nm_per_u, ff.a_rad_s, ff.damping_nms_per_rad
        self.ff = Feedforward(
            j_shaft=p.j_shaft_kgm2, j_veh=p.vehicle.j_veh_kgm2, k_nm_per_u=ff.k_nm_per_u, a_rad_s=ff.a_rad_s,
            damping=ff.damping_nms_per_rad, lambda_rad_s=ff.lambda_rad_s, dt=dt, dp_nominal_pa=p.dp_nominal_pa,
            damping_compensation=ff.damping_compensation, pressure_compensation=ff.pressure_compensation,
            enabled=ff.enabled, inversion=ff.inversion, u_limits=(lim.u_min, lim.u_max),
        )
        self.fb = Feedback(self.design, anti_windup=fb.anti_windup)
        self.recovery = SaturationRecovery(fb.recovery_tau_s, fb.recovery_torque_nm, fb.recovery_max_tau_s,
                                           p.j_shaft_kgm2, dt)
        self.adaptive = AdaptiveGain(ff.adapt_rate_per_s, ff.adapt_limits, dt)
        self.prediction_s = ff.prediction_s if o.order == 3 else 0.0
        self.u_min, self.u_max, self.safe_u = lim.u_min, lim.u_max, lim.safe_u
        self.du_max = lim.u_rate_per_s * dt if lim.u_rate_per_s else math.inf
        self.t_sign = float(p.torque_sign)
        self.t_offset = p.torque_offset_nm
        self.u = self.safe_u
        self.flags = 0  # the last step's (the recovery reads it: was U clamped?)
        self.last = Step(self.safe_u, 0.0, 0.0, 0.0, 0.0, 0.0, 0)
        self._k_dp = speed_filter_gain(p.dp_filter_rad_s, dt)  # 1: no dP filter
        self._dp = p.dp_nominal_pa
        self.speed_est: IntervalSpeed | None = None
        if p.speed_interval is not None:
            self.speed_est = IntervalSpeed(p.speed_interval, j_shaft=p.j_shaft_kgm2, k_nm_per_u=ff.k_nm_per_u,
                                           a_rad_s=ff.a_rad_s, damping_nms_per_rad=ff.damping_nms_per_rad,
                                           dp_nominal_pa=p.dp_nominal_pa, dt=dt)
        g = p.resonance_guard
        self.guard: ResonanceGuard | None = None
        self.fast_obs: TorqueObserver | None = None
        self.guard_tripped_now = False  # this step tripped the guard (the tick reports it as an event)
        self._kw_fb = 1.0  # the fallback's low-pass on the reading for the feedback (interval estimator only)
        self._w_lp = 0.0
        self.w_fb = 0.0  # the speed the feedback saw in the last step [rad/s]
        # the fallback's inversion bandwidth: the model inversion's gain moves (its state is the swashplate
        # model's, so nothing jumps); a Tustin filter (eq. 16) runs a second one at the new lambda alongside
        self._gl0 = self._gl1 = getattr(self.ff.inv, "gl", 0.0)
        self._inv_fast: ActuatorInversion | None = None
        if g is not None:
            self.guard = ResonanceGuard(g.band_hz, g.amplitude_nm, g.lobes, g.growth_min, g.blend_s, dt)
            self.fast_obs = TorqueObserver(o.j_trans, g.pole_rad_s, dt, 3)
            if self.speed_est is not None:
                self._kw_fb = speed_filter_gain(g.speed_filter_rad_s, dt)
            inv = self.ff.inv
            if g.lambda_rad_s is not None:
                if isinstance(inv, ModelInversion):
                    self._gl1 = (1.0 - math.exp(-g.lambda_rad_s * dt)) / inv.ea
                elif ff.enabled:
                    self._inv_fast = ActuatorInversion(ff.a_rad_s, g.lambda_rad_s, dt)

    @classmethod
    def from_config(cls, cfg, design: FeedbackDesign | None = None) -> Controller:  # noqa: ANN001 - a Config
        from vvdyno_rt.control.from_config import controller

        return cls(controller(cfg), design)

    @property
    def theta(self) -> list[float]:
        """The adaptive feedforward gains [pumping, motoring] (control/adaptive.py)."""
        return self.adaptive.theta

    @theta.setter
    def theta(self, value: list[float]) -> None:
        self.adaptive.theta = list(value)

    def reset(self, w: float, t_meas_raw: float, dp_pa: float, u_now: float | None = None,
              resume: bool = False) -> None:
        """Bumpless start: w_v = w, observer at (w, T_meas); the inversion starts from the swashplate at u_now (the
        safe command unless given), the Tustin filter at its steady state. resume: after a loop gap of a few
        periods the swashplate is where the inversion's model has it (the drive held or had just dropped the
        last command), and the learned torque gains stay (the rig did not change)."""
        t_meas = self.t_sign * t_meas_raw - self.t_offset
        self._dp = dp_pa
        self.observer.reset(w, t_meas)
        self.vehicle.reset(w)
        if resume and u_now is None:
            u_now = getattr(self.ff.inv, "x", None)  # the model inversion's swashplate (None: Tustin, steady state)
        self.u = self.safe_u if u_now is None else u_now
        self.ff.reset(t_meas, self.vehicle.road.torque(w), w, dp_pa, x_now=self.u)
        self.fb.reset(w)
        if self.speed_est is not None:
            self.speed_est.reset(w, self.u, keep_bias=resume)
        self.recovery.reset()
        if not resume:
            self.adaptive.reset()
        self.flags = 0
        self.last = Step(self.u, w, t_meas, self.ff.t_ff, 0.0, 0.0, 0)
        if self.guard is not None:
            self._w_lp = w
            self.fast_obs.reset(w, t_meas)
            if self._inv_fast is not None:
                self._inv_fast.reset(self.ff.d_cmd)
            self.guard.reset()
            self.guard_tripped_now = False

    def step(self, w: float, t_meas_raw: float, dp_pa: float, fresh: bool = True) -> Step:
        """fresh: w and t_meas_raw are a new cell sample (False: the held one; only the interval estimator reads it)."""
        if not (math.isfinite(w) and math.isfinite(t_meas_raw) and math.isfinite(dp_pa)):
            self.flags = FLAG_NONFINITE
            self.u = self.safe_u
            last = self.last
            self.last = out = Step(self.safe_u, last.w_v, last.t_veh_hat, last.t_ff, last.u_ff, last.u_fb,
                                   FLAG_NONFINITE)
            return out
        t_meas = self.t_sign * t_meas_raw - self.t_offset
        if self._k_dp != 1.0:
            self._dp = dp_pa = self._dp + self._k_dp * (dp_pa - self._dp)
        obs = self.observer
        t_hat = obs.step(t_meas, w)
        est = self.speed_est
        w_fb = obs.w_fb if est is None else est.step(w, obs.t_ff, self.u, dp_pa, fresh)  # (self.u: the command last sent)
        w_v = self.vehicle.step(t_hat)
        t_use = obs.t_ff + self.prediction_s * obs.t_rate if self.prediction_s else obs.t_ff  # i11: the feedforward's estimate
        flags = 0
        g = self.guard
        if g is not None:
            t_fast = self.fast_obs.step(t_meas, w)
            self.guard_tripped_now = g.step(t_meas)
            if est is not None:
                self._w_lp += self._kw_fb * (w - self._w_lp)
            if g.tripped:
                beta = g.beta
                t_use += beta * (t_fast - t_use)
                if est is not None:  # the interval estimate's rigid model lacks the mode: the reading takes over
                    w_fb += beta * (self._w_lp - w_fb)
                if self._gl1 != self._gl0:
                    self.ff.inv.gl = self._gl0 + beta * (self._gl1 - self._gl0)
                flags = FLAG_RESONANCE_FALLBACK
        u_ff = self.ff.step(t_use, self.vehicle.road.torque(w_v), w_v, dp_pa)
        if self._inv_fast is not None:  # (a guard with a Tustin inversion: the fast filter stays warm)
            u_fast = self._inv_fast.step(self.ff.d_cmd)
            if g.tripped:
                u_ff += g.beta * (u_fast - u_ff)
        rec = self.recovery
        self.w_fb = w_fb
        e = w_v - w_fb  # the speed the feedback sees
        if rec.on and (self.flags & SATURATED or rec.delta != 0.0 or rec.hold is not None):
            e = rec.error(e, self.flags)  # (otherwise it would return e unchanged)
        if rec.delta != 0.0:
            flags |= FLAG_RECOVERING
        fb = self.fb
        # the band boost (if any) is for tracking in the linear range: not while U was clamped or the recovery runs
        u_fb = fb.step(e, w, not (flags & FLAG_RECOVERING or self.flags & SATURATED))
        u_ff = self.adaptive.scale(u_ff, u_fb, w)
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
        self.u = u
        self.flags = flags
        self.last = out = _new(Step, (u, w_v, t_hat, self.ff.t_ff, u_ff, u_fb, flags))  # Step(...), no frame
        return out
