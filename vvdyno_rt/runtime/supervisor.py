"""The safety state machine (docs/supervisor.md#states). Pure: time comes in as an argument, events go out as a list.

    WAIT_SENSORS -> READY -> RUNNING -> FAULT (latched until reset) ;  STOPPING on SIGTERM (final)

WAIT_SENSORS  until the torque cell and the drive's status are fresh for `fresh_ticks` ticks
READY         sensors fresh, dyno held at the safe command; a fresh enable (ControlRequest or --autostart) -> RUNNING
RUNNING       the controller's command goes out; enable dropped, or not refreshed for enable_timeout_ms -> READY
FAULT         any fault: stale torque cell, a silent drive (DRIVE_STALE), E2E errors above the limit, overspeed, torque out of range,
              non-finite values, saturation held too long, bus error / interface down, repeated overruns or one long stall,
              dyno drive fault bits (the event names them: emergency stop, ...), a second controller sending DynoCommand, an implausible torque cell (status
              bits, steps no shaft can make, replayed / conflicting frames: CELL_IMPLAUSIBLE), a dead logger or a
              full telemetry ring (TELEMETRY). The command goes to the safe value (at once, or ramped). Latched:
              only a reset request (rising edge) leaves it, back to WAIT_SENSORS -- accepted only when the fault's
              cause has cleared and |w| < reset_max_speed_rpm (cause_cleared); a refused reset is an event.

ControlRequests are authenticated in the codec (bus/codec.py ControlAuth); the ones it refused are reported
here as rate-limited "control_refused" events (they never change the state).
STOPPING      shutdown: safe command, nothing leaves it.
"""

from __future__ import annotations

import math
from vvdyno_rt.config import SupervisorConfig
from vvdyno_rt.control.ringing import RingMeter
from vvdyno_rt.flags import Fault, State, dyno_fault_names

_RUNNING = State.RUNNING
from vvdyno_rt.units import RPM_RAD_S


class StartRule:
    """When RUNNING starts, and whether it is a resume -- from the sequence of tick-end states alone, so the
    daemon's supervisor and the golden replay's recorded one (replay.py) decide the same way:
      started  this tick entered RUNNING (the controller is reset bumplessly);
      resumed  ... and the tick before it was the only non-RUNNING tick after RUNNING (a loop gap, a late
               command, an enable dropped for one tick): the controller keeps what it learned."""

    __slots__ = ("h1", "h2", "started", "resumed")

    def __init__(self) -> None:
        self.h1 = self.h2 = State.WAIT_SENSORS
        self.started = self.resumed = False

    def begin(self, state_before: State) -> None:
        """At the start of a tick, with the state the last tick ended in."""
        self.h2, self.h1 = self.h1, state_before
        self.started = self.resumed = False

    def end(self, state_after: State) -> None:
        self.started = state_after == State.RUNNING and self.h1 != State.RUNNING
        self.resumed = self.started and self.h2 == State.RUNNING


class Tare:
    """The torque cell's zero, taken once at the first READY (docs/supervisor.md#tare): with the shaft at rest and the dyno at the
    safe U, the newest cell samples are averaged over window_s; t_offset = sign * mean(raw) is the offset the
    controller then subtracts (T = sign * raw - t_offset). Pure: fed by the supervisor, read by the Tick.
      pending  collecting (RUNNING waits);  done: offset_nm is the tared zero;  skipped: the shaft moved (the
      configured offset stays);  failed: the zero is implausible (the supervisor latches fault TARE)."""

    __slots__ = ("n_need", "rest", "max_dev", "sign", "configured", "status", "n", "sum", "sum2", "w_sum",
                 "offset_nm", "detail")

    def __init__(self, window_s: float, dt: float, rest_rad_s: float, max_offset_nm: float, sign: float,
                 configured_offset_nm: float):
        self.n_need = max(1, int(round(window_s / dt)))
        self.rest, self.max_dev = rest_rad_s, max_offset_nm
        self.sign, self.configured = float(sign), float(configured_offset_nm)
        self.status = "pending"
        self.n = 0
        self.sum = self.sum2 = self.w_sum = 0.0
        self.offset_nm: float | None = None
        self.detail: dict = {}

    @property
    def pending(self) -> bool:
        return self.status == "pending"

    def restart(self) -> None:
        """Take the zero again (after a reset of fault TARE)."""
        self.status = "pending"
        self.n = 0
        self.sum = self.sum2 = self.w_sum = 0.0
        self.offset_nm = None
        self.detail = {}

    def feed(self, w: float, t_raw: float) -> str:
        """One new cell sample (speed, raw torque); returns the status after it."""
        if abs(w) > self.rest or not math.isfinite(t_raw):
            self.status = "skipped"
            self.detail = {"reason": f"shaft moving at {w / RPM_RAD_S:.2f} rpm (rest: |w| <= {self.rest / RPM_RAD_S:g} rpm)"
                           if math.isfinite(w) and abs(w) > self.rest else "non-finite torque",
                           "samples": self.n, "offset_nm": self.configured}
            return self.status
        self.n += 1
        self.sum += t_raw
        self.sum2 += t_raw * t_raw
        self.w_sum += w
        if self.n < self.n_need:
            return self.status
        mean = self.sum / self.n
        std = math.sqrt(max(0.0, self.sum2 / self.n - mean * mean))
        off = self.sign * mean
        self.detail = {"offset_nm": round(off, 6), "configured_offset_nm": self.configured, "samples": self.n,
                       "std_nm": round(std, 4), "w_mean_rpm": round(self.w_sum / self.n / RPM_RAD_S, 4),
                       "max_offset_nm": self.max_dev}
        if abs(off - self.configured) > self.max_dev:
            self.status = "failed"
        else:
            self.status = "done"
            self.offset_nm = off
        return self.status


def cell_step_limits(cfg: SupervisorConfig, j_shaft_kgm2: float, k_nm_per_u: float,
                     dt: float) -> tuple[float, float, float, float, float]:
    """The torque cell's physical step limits for :class:`~vvdyno_rt.bus.rx.RxState` (``cell_limits``):
    (max |dw/dt| rad/s^2, max |dT/dt| N*m/s, speed margin rad/s, torque margin N*m, nominal period s).
    The shaft cannot accelerate faster than all the torque on it allows: the cell's range (torque_limit_nm) plus
    the dyno's full displacement (K N*m per unit U at nominal pressure), over the shaft inertia, times
    cell_accel_factor for pressure above nominal and the like."""
    dw = cfg.cell_accel_factor * (cfg.torque_limit_nm + k_nm_per_u) / j_shaft_kgm2
    return (dw, cfg.cell_torque_slew_nm_per_ms * 1e3, cfg.cell_speed_margin_rpm * RPM_RAD_S,
            cfg.cell_torque_margin_nm, dt)


OSCILLATION_CLIP = 3.0  # the high-passed torque is clipped at this many times the limit (control/ringing.py RingMeter)
DRIVE_STALE_CYCLES = 3  # the drive's status may miss two frames; the third missing one is DRIVE_STALE
DRIVE_CYCLE_UNKNOWN_MS = 100.0  # a DynoStatus without a DBC cycle time (event-driven): assumed cycle for the limit


def drive_stale_limit_ms(cfg: SupervisorConfig, cycle_ms: float | None) -> float:
    """The drive status's staleness limit [ms] (docs/supervisor.md#faults): supervisor.drive_stale_ms when set,
    else DRIVE_STALE_CYCLES cycles of the DBC's DynoStatus cycle time, and never less than the cell's stale_ms plus
    one cycle (a loop run slowly with a wide stale_ms -- a guest, a hub -- sees the drive's frames just as late)."""
    if cfg.drive_stale_ms is not None:
        return float(cfg.drive_stale_ms)
    cyc = float(cycle_ms) if cycle_ms else DRIVE_CYCLE_UNKNOWN_MS
    return max(DRIVE_STALE_CYCLES * cyc, cfg.stale_ms + cyc)


class Supervisor:
    def __init__(self, cfg: SupervisorConfig, dt: float, safe_u: float = 0.0, fresh_ticks: int = 10,
                 torque_sign: float = 1.0, torque_offset_nm: float = 0.0, drive_stale_s: float = math.inf):
        self.cfg = cfg
        # the drive's status older than this outside WAIT_SENSORS: DRIVE_STALE (drive_stale_limit_ms; inf: a source
        # whose drive cannot fall silent, the plant model)
        self.drive_stale_s = drive_stale_s
        # the cell's zero at the first READY (None: tare off); torque_sign / _offset_nm: controller.sensors
        self.tare = (Tare(cfg.tare_window_s, dt, cfg.tare_rest_rpm * RPM_RAD_S, cfg.tare_max_offset_nm, torque_sign,
                          torque_offset_nm) if cfg.tare else None)
        self.dt = dt
        self.safe_u = safe_u
        self.stale_s = cfg.stale_ms / 1000.0
        self._sat_hold_s = cfg.saturation_hold_s
        self.overspeed = cfg.overspeed_rpm * RPM_RAD_S
        self.torque_limit = cfg.torque_limit_nm
        self.fresh_ticks = fresh_ticks
        self.autostart = cfg.autostart
        self.state = State.WAIT_SENSORS
        self.fault = Fault.NONE
        self.fault_detail: dict = {}
        self.events: list[tuple[float, str, str, dict]] = []
        self._fresh = 0
        self._sat_s = 0.0
        # the saturated share of the RUNNING ticks, an exponential average over saturation_hold_s: a limit cycle
        # (bang-bang through a compliant shaft) saturates most ticks in runs far shorter than the hold
        self._sat_duty = 0.0
        self._duty_k = min(1.0, dt / cfg.saturation_hold_s)
        self._duty_max = cfg.saturation_duty_max
        # shaft oscillation (OSCILLATION): the cell torque's RMS above oscillation_above_hz, squared limit
        self.osc = (RingMeter(cfg.oscillation_above_hz, cfg.oscillation_window_s, dt,
                              OSCILLATION_CLIP * cfg.oscillation_limit_nm)
                    if cfg.oscillation_limit_nm is not None else None)
        self._osc_lim2 = cfg.oscillation_limit_nm ** 2 if cfg.oscillation_limit_nm is not None else math.inf
        self._osc_hold = cfg.oscillation_hold_s
        self._osc_over = 0.0  # how long the RMS has been above the limit without a break [s]
        self._e2e_bucket = 0.0
        self._e2e_leak = cfg.e2e_error_limit / cfg.e2e_window_s * dt
        self._e2e_seen = 0
        self._foreign_seen = 0
        # torque-cell plausibility: one leaky bucket per reason (status, step, sequence)
        self._cell_leak = cfg.cell_implausible_limit / cfg.cell_implausible_window_s * dt
        self._cell_seen = [0, 0, 0]
        self._cell_bucket = [0.0, 0.0, 0.0]
        self._status_bad_t = -math.inf  # when the last status-bad cell frame was seen
        self._reset_prev = False
        self._u_out = safe_u
        self._ramp = (cfg.safe_ramp_per_s * dt) if cfg.safe_ramp_per_s else math.inf
        # started: this tick entered RUNNING (the tick resets the controller bumplessly); resumed: ... after
        # exactly one non-RUNNING tick (a loop gap, a late command): the controller keeps what it learned. A rule
        # on the state sequence alone (StartRule), which the golden replay applies to the recorded commands.
        self.started = False
        self.resumed = False
        self._rule = StartRule()
        # enable / reset / refused requests (see _enable_fresh, cause_cleared, _control_refused_events)
        self.enable_timeout_s = cfg.enable_timeout_ms / 1000.0
        self.reset_max_speed = cfg.reset_max_speed_rpm * RPM_RAD_S
        self.reset_quiet_s = cfg.reset_quiet_ms / 1000.0
        self._enable_seq = -1
        self._enable_t = -math.inf  # when the last enable request (enable = 1) arrived
        self._t_foreign = -math.inf  # last tick a foreign DynoCommand was seen
        self._t_overrun = -math.inf  # last tick with overruns or a stall
        self._refused_seen = 0
        self._refused_event_t = -math.inf
        self._refused_event_n = 0

    def _drive_age_detail(self, age_s: float) -> dict:
        limit_ms = round(self.drive_stale_s * 1000.0, 3)
        if math.isinf(age_s):
            return {"age_ms": None, "never_seen": True, "limit_ms": limit_ms}
        return {"age_ms": round(age_s * 1000.0, 3), "limit_ms": limit_ms}

    # ------------------------------------------------------------------ transitions
    def _to(self, now: float, state: State, level: str = "info", **detail) -> None:
        if state != self.state:
            self.events.append((now, level, "state", {"from": self.state.name, "to": state.name, **detail}))
            self.state = state

    def trip(self, now: float, fault: Fault, **detail) -> None:
        """Enter FAULT (latched). The first fault is kept; later ones are logged as events only."""
        if self.state == State.STOPPING:
            return
        if self.state != State.FAULT:
            self.fault = fault
            self.fault_detail = detail
            self.events.append((now, "error", "fault", {"fault": fault.name, "code": int(fault), **detail}))
            self._to(now, State.FAULT, "error", fault=fault.name)
        elif fault != self.fault:
            self.events.append((now, "warning", "fault_also", {"fault": fault.name, **detail}))

    def stop(self, now: float, reason: str = "SIGTERM") -> None:
        self._to(now, State.STOPPING, reason=reason)

    # ------------------------------------------------------------------ the tick
    def update(self, now: float, **inputs) -> State:
        """One tick with the inputs as keywords (tests, tools): see :class:`vvdyno_rt.runtime.tick.Reading` for them."""
        from vvdyno_rt.runtime.tick import Reading

        return self.step(now, Reading(**inputs))

    def step(self, now: float, r) -> State:  # noqa: ANN001 - a vvdyno_rt.runtime.tick.Reading (duck-typed)
        """One tick. ``r.enable`` is the newest accepted ControlRequest's enable bit and ``r.enable_seq`` the count
        of accepted ControlRequests: the enable is fresh for enable_timeout_ms after the request that carried it
        (without ``enable_seq`` every tick's ``enable`` counts as a new request). ``r.control_refused``: (requests
        the codec refused so far, the last reason). Sets ``started`` / ``resumed`` (StartRule)."""
        rule = self._rule
        before = self.state
        rule.h2, rule.h1 = rule.h1, before  # rule.begin(before), inlined: this runs every tick of every mode
        osc = self.osc
        if osc is not None:
            if r.cell_new:
                x = r.t_meas
                if x - x == 0.0:  # finite (NaN and inf are NONFINITE's business)
                    osc.step(x)
            self._osc_over = self._osc_over + self.dt if osc.ms > self._osc_lim2 else 0.0
        if before is _RUNNING:
            # The common tick, decided cheaply (inlined here: it runs every tick of every mode): RUNNING, nothing
            # new on any error count, every bucket empty, the cell fresh and in range, the enable on, not saturated
            # too long -- then the full rules below would keep RUNNING and change only what this changes. Any
            # other case changes nothing here (but the idempotent enable bookkeeping): the full rules decide.
            cs, cb = self._cell_seen, self._cell_bucket
            w, t_meas = r.w, r.t_meas
            if (r.bus_ok and r.telemetry_ok and not r.consecutive_overruns and not r.stalled_periods
                    and not r.dyno_fault_bits and r.e2e_errors_total == self._e2e_seen and not self._e2e_bucket
                    and r.foreign_commands == self._foreign_seen and r.control_refused[0] == self._refused_seen
                    and r.cell_status_bad == cs[0] and r.cell_step_bad == cs[1] and r.cell_sequence_bad == cs[2]
                    and not (cb[0] or cb[1] or cb[2]) and r.sensor_age_s <= self.stale_s
                    and r.drive_age_s <= self.drive_stale_s
                    and abs(w) <= self.overspeed and abs(t_meas) <= self.torque_limit  # NaN fails these too
                    and self._osc_over <= self._osc_hold):
                if r.saturated:
                    sat_s = self._sat_s + self.dt
                    duty = self._sat_duty + self._duty_k * (1.0 - self._sat_duty)
                else:
                    sat_s = 0.0
                    duty = self._sat_duty - self._duty_k * self._sat_duty
                if (sat_s <= self._sat_hold_s and duty <= self._duty_max
                        and (self._enable_fresh(now, r.enable, r.enable_seq) or self.autostart)):
                    self._sat_s = sat_s
                    self._sat_duty = duty
                    self._reset_prev = r.reset
                    if self.started:  # (the flags are False on every steady tick after the first)
                        rule.started = rule.resumed = self.started = self.resumed = False
                    return _RUNNING
        st = self._decide_full(now, r)
        started = st == _RUNNING and before != _RUNNING
        rule.started = self.started = started
        rule.resumed = self.resumed = started and rule.h2 == _RUNNING
        return st

    def _decide_full(self, now: float, r) -> State:  # noqa: ANN001
        sensor_age_s, w, t_meas = r.sensor_age_s, r.w, r.t_meas
        e2e_errors_total, bus_ok = r.e2e_errors_total, r.bus_ok
        consecutive_overruns, stalled_periods = r.consecutive_overruns, r.stalled_periods
        saturated, dyno_fault_bits, foreign_commands = r.saturated, r.dyno_fault_bits, r.foreign_commands
        enable, reset, enable_seq = r.enable, r.reset, r.enable_seq
        telemetry_ok, telemetry_detail = r.telemetry_ok, r.telemetry_detail
        cell_status_bad, cell_status_bits = r.cell_status_bad, r.cell_status_bits
        cell_step_bad, cell_sequence_bad = r.cell_step_bad, r.cell_sequence_bad
        control_refused = r.control_refused
        st = self.state
        reset_edge = reset and not self._reset_prev
        self._reset_prev = reset
        if st == State.STOPPING:
            return st
        if control_refused[0] != self._refused_seen:
            self._control_refused_events(now, control_refused)
        enable = self._enable_fresh(now, enable, enable_seq)
        if foreign_commands > self._foreign_seen:
            self._t_foreign = now
        if consecutive_overruns or stalled_periods:
            self._t_overrun = now
        # E2E errors: a leaky bucket of e2e_error_limit within e2e_window_s
        new_e2e = e2e_errors_total - self._e2e_seen
        self._e2e_seen = e2e_errors_total
        b = self._e2e_bucket + (new_e2e if new_e2e > 0 else 0) - self._e2e_leak
        self._e2e_bucket = b if b > 0.0 else 0.0
        fresh = sensor_age_s <= self.stale_s
        drive_age_s = r.drive_age_s
        drive_fresh = drive_age_s <= self.drive_stale_s
        cs, cb = self._cell_seen, self._cell_bucket
        if (cell_status_bad == cs[0] and cell_step_bad == cs[1] and cell_sequence_bad == cs[2]
                and not (cb[0] or cb[1] or cb[2])):
            cell_reason = None  # nothing new and the buckets empty: _cell_plausibility would change nothing
        else:
            cell_reason = self._cell_plausibility(now, st, cell_status_bad, cell_step_bad, cell_sequence_bad)
        if st == State.FAULT:
            self._foreign_seen = foreign_commands  # a reset is judged on the frames after it (reset_quiet_ms)
            why = self.cause_cleared(now, fresh=fresh, w=w, t_meas=t_meas, bus_ok=bus_ok,
                                     dyno_fault_bits=dyno_fault_bits, telemetry_ok=telemetry_ok,
                                     drive_fresh=drive_fresh) if reset_edge else None
            if reset_edge and why is not None:
                self.events.append((now, "warning", "reset_refused", {"fault": self.fault.name, "reason": why}))
            elif reset_edge:
                self.events.append((now, "info", "reset", {"fault": self.fault.name}))
                if self.fault == Fault.TARE and self.tare is not None:
                    self.tare.restart()  # the zero is taken again at the next READY, before RUNNING
                self.fault = Fault.NONE
                self.fault_detail = {}
                self._fresh = 0
                self._sat_s = 0.0
                self._e2e_bucket = 0.0
                self._cell_bucket[0] = self._cell_bucket[1] = self._cell_bucket[2] = 0.0
                self._to(now, State.WAIT_SENSORS)
            return self.state
        # faults that apply in every active state
        if not bus_ok:
            self.trip(now, Fault.BUS)
        elif consecutive_overruns >= self.cfg.max_consecutive_overruns:
            self.trip(now, Fault.OVERRUN, consecutive=consecutive_overruns)
        elif st == State.RUNNING and stalled_periods >= self.cfg.max_stall_periods:
            # one stall this long: the drive ran without commands (its own timeout put it at U = 0) and the
            # shaft got away from w_v; carrying on would slam the dyno to catch up. Latched, operator reset.
            self.trip(now, Fault.OVERRUN, stalled_ms=round(stalled_periods * self.dt * 1e3, 3))
        elif not telemetry_ok:
            # the run is its record: a dead logger, a write error or a full disk is a fault, not silent loss
            self.trip(now, Fault.TELEMETRY, **(telemetry_detail or {}))
        elif self._e2e_bucket > self.cfg.e2e_error_limit:
            self.trip(now, Fault.E2E, errors_total=e2e_errors_total)
        elif cell_reason is not None:
            self._trip_cell(now, cell_reason, cell_status_bits, cell_status_bad, cell_step_bad, cell_sequence_bad)
        elif st != State.WAIT_SENSORS and not fresh:
            if now - self._status_bad_t <= self.stale_s:  # frames arrive, but flagged invalid: not a silent cell
                self._trip_cell(now, "status", cell_status_bits, cell_status_bad, cell_step_bad, cell_sequence_bad,
                                age_ms=round(sensor_age_s * 1000.0, 3))
            else:
                self.trip(now, Fault.STALE_SENSOR, age_ms=round(sensor_age_s * 1000.0, 3))
        elif st != State.WAIT_SENSORS and not drive_fresh:
            # the drive's pressure, fault and E-stop bits come only with its status: a silent drive is a fault
            self.trip(now, Fault.DRIVE_STALE, **self._drive_age_detail(drive_age_s))
        elif fresh and not (math.isfinite(w) and math.isfinite(t_meas)):
            self.trip(now, Fault.NONFINITE)
        elif fresh and abs(w) > self.overspeed:
            self.trip(now, Fault.OVERSPEED, w_rpm=round(w / RPM_RAD_S, 1))
        elif fresh and abs(t_meas) > self.torque_limit:
            self.trip(now, Fault.TORQUE_RANGE, t_meas_nm=round(t_meas, 2))
        elif dyno_fault_bits and st != State.WAIT_SENSORS:
            self.trip(now, Fault.DYNO_FAULT, bits=int(dyno_fault_bits), names=dyno_fault_names(int(dyno_fault_bits)))
        elif foreign_commands > self._foreign_seen:
            self.trip(now, Fault.SECOND_CONTROLLER, frames=int(foreign_commands))
        self._foreign_seen = foreign_commands
        if self.state == State.FAULT:
            return self.state
        if st == State.RUNNING and stalled_periods >= self.cfg.gap_safe_periods:
            # a gap shorter than a stall fault: whatever the controller computed across it (the shaft moved while
            # the drive held or dropped the command) must not go out. This tick's command is the safe one; the
            # enable (or autostart) takes it back to RUNNING next tick with a bumpless restart of the controller.
            self._to(now, State.READY, reason="gap", gap_ms=round(stalled_periods * self.dt * 1e3, 3))
            return self.state
        if st == State.RUNNING:
            self._sat_s = self._sat_s + self.dt if saturated else 0.0
            self._sat_duty += self._duty_k * ((1.0 if saturated else 0.0) - self._sat_duty)
            if self._sat_s > self._sat_hold_s:
                self.trip(now, Fault.SATURATION, held_s=round(self._sat_s, 3))
                return self.state
            if self._sat_duty > self._duty_max:
                self.trip(now, Fault.SATURATION, reason="duty", duty=round(self._sat_duty, 3),
                          window_s=self._sat_hold_s, duty_max=self._duty_max)
                return self.state
            if self._osc_over > self._osc_hold:
                c = self.cfg
                self.trip(now, Fault.OSCILLATION, rms_nm=round(math.sqrt(self.osc.ms), 2), held_s=round(self._osc_over, 3),
                          limit_nm=c.oscillation_limit_nm, above_hz=c.oscillation_above_hz,
                          window_s=c.oscillation_window_s, hold_s=c.oscillation_hold_s)
                return self.state
            if not (enable or self.autostart):
                if self._enable_expired:
                    self.events.append((now, "warning", "enable_expired",
                                        {"age_ms": round((now - self._enable_t) * 1e3, 1),
                                         "timeout_ms": self.cfg.enable_timeout_ms}))
                self._to(now, State.READY, reason="enable_expired" if self._enable_expired else "disabled")
        elif st == State.WAIT_SENSORS:
            self._fresh = self._fresh + 1 if fresh and drive_fresh else 0
            if self._fresh >= self.fresh_ticks:
                self._to(now, State.READY)
        elif st == State.READY:
            tare = self.tare
            if tare is not None and tare.pending:  # the first READY: the cell's zero before anything runs
                if r.cell_new and fresh:
                    status = tare.feed(w, t_meas)
                    if status == "done":
                        self.events.append((now, "info", "tare", dict(tare.detail)))
                    elif status == "skipped":
                        self.events.append((now, "warning", "tare_skipped", dict(tare.detail)))
                    elif status == "failed":
                        self.trip(now, Fault.TARE, **tare.detail)
                        return self.state
                if tare.pending:
                    return self.state
            if enable or self.autostart:
                self._sat_s = 0.0
                self._sat_duty = 0.0
                self._to(now, State.RUNNING)
        return self.state

    @property
    def tare_offset_nm(self) -> float | None:
        """The tared zero of the torque cell (None: not taken -- tare off, skipped, or pending)."""
        t = self.tare
        return t.offset_nm if t is not None else None

    def tare_summary(self) -> dict:
        """What the tare did, for the run meta (tare_json) and the summary: status, the offset in use (the tared
        zero, else the configured one), the zero measured at rest (done / failed) and the detail."""
        t = self.tare
        if t is None:
            return {"status": "off"}
        out = {"status": t.status, "offset_nm": t.offset_nm if t.offset_nm is not None else t.configured}  # in use
        if t.status in ("done", "failed"):
            out["measured_nm"] = t.detail.get("offset_nm")  # the zero the cell showed at rest
        return {**out, **{k: v for k, v in t.detail.items() if k != "offset_nm"}}

    def late(self, now: float, late_ms: float) -> None:
        """This tick's command would go out late_ms after its wake-up (stopped or starved mid-tick): READY for
        this tick (the safe command instead of a stale one, the controller not stepped), a resume next tick -- or,
        as long as a stall of max_stall_periods, the OVERRUN fault: the stall rule needs RUNNING, and the next
        tick, which sees the gap, would find READY (seen in CI: a 0.3 s SIGSTOP mid-tick resumed RUNNING)."""
        if self.state == State.RUNNING:
            if late_ms >= self.cfg.max_stall_periods * self.dt * 1e3:
                self.trip(now, Fault.OVERRUN, stalled_ms=round(late_ms, 3), reason="late")
            else:
                self._to(now, State.READY, reason="late", late_ms=round(late_ms, 3))

    # ------------------------------------------------------------------ torque-cell plausibility
    _CELL_REASONS = ("status", "step", "sequence")

    def _cell_plausibility(self, now: float, st: State, status_bad: int, step_bad: int,
                           sequence_bad: int) -> str | None:
        """Fill the three leaky buckets (cell_implausible_limit within cell_implausible_window_s) with the new
        counts; the reason whose bucket overflowed, else None. Status frames count once sensors were fresh
        (a cell that reports invalid while starting up keeps the supervisor in WAIT_SENSORS, not FAULT)."""
        seen, bucket, leak = self._cell_seen, self._cell_bucket, self._cell_leak
        limit = self.cfg.cell_implausible_limit
        reason = None
        for i, total in ((0, status_bad), (1, step_bad), (2, sequence_bad)):
            new = total - seen[i]
            seen[i] = total
            if new < 0 or (i == 0 and st == State.WAIT_SENSORS):
                new = 0
            elif i == 0 and new:
                self._status_bad_t = now
            b = bucket[i] + new - leak
            b = b if b > 0.0 else 0.0
            bucket[i] = b
            if b > limit and reason is None:
                reason = self._CELL_REASONS[i]
        return reason

    def _trip_cell(self, now: float, reason: str, bits: int, status_bad: int, step_bad: int, sequence_bad: int,
                   **extra) -> None:
        detail = {"reason": reason, "status_frames": int(status_bad), "step_frames": int(step_bad),
                  "sequence_frames": int(sequence_bad), **extra}
        if reason == "status":
            detail["bits"] = int(bits)
        self.trip(now, Fault.CELL_IMPLAUSIBLE, **detail)
    # ------------------------------------------------------------------ enable, reset, refused requests
    def _enable_fresh(self, now: float, enable: bool, enable_seq: int | None) -> bool:
        """The enable as the state machine sees it: requested, and refreshed within enable_timeout_ms."""
        if enable_seq is None or enable_seq != self._enable_seq:  # a new accepted request (or no seq: every tick)
            if enable_seq is not None:
                self._enable_seq = enable_seq
            if enable:
                self._enable_t = now
        self._enable_expired = bool(enable) and now - self._enable_t > self.enable_timeout_s
        return bool(enable) and not self._enable_expired

    _enable_expired = False

    def cause_cleared(self, now: float, *, fresh: bool, w: float, t_meas: float, bus_ok: bool = True,
                      dyno_fault_bits: int = 0, telemetry_ok: bool = True, drive_fresh: bool = True) -> str | None:
        """None when a reset of the latched fault may be accepted now, else why not: the torque cell must be
        fresh (the speed known), the shaft slower than reset_max_speed_rpm, and the fault's own cause gone."""
        f = self.fault
        if not fresh:
            return "torque cell not fresh (speed unknown)"
        if not math.isfinite(w) or not math.isfinite(t_meas):
            return "non-finite measurement"
        if abs(w) >= self.reset_max_speed:
            return f"shaft at {abs(w) / RPM_RAD_S:.0f} rpm, reset only below {self.cfg.reset_max_speed_rpm:g} rpm"
        if f == Fault.E2E and self._e2e_bucket >= self.cfg.e2e_error_limit:
            return "E2E errors still above the limit"
        if f == Fault.OVERSPEED and abs(w) > self.overspeed:
            return "still overspeed"
        if f == Fault.TORQUE_RANGE and abs(t_meas) > self.torque_limit:
            return "torque still out of range"
        if f == Fault.BUS and not bus_ok:
            return "bus still failing"
        if f == Fault.DYNO_FAULT and dyno_fault_bits:
            names = ", ".join(dyno_fault_names(int(dyno_fault_bits)))
            return f"dyno fault bits still set (0x{int(dyno_fault_bits):02X}: {names})"
        if f == Fault.DRIVE_STALE and not drive_fresh:
            return "the drive's status is still not arriving"
        if f == Fault.SECOND_CONTROLLER and now - self._t_foreign < self.reset_quiet_s:
            return f"a foreign DynoCommand within the last {self.cfg.reset_quiet_ms:g} ms"
        if f == Fault.OVERRUN and now - self._t_overrun < self.reset_quiet_s:
            return f"an overrun or stall within the last {self.cfg.reset_quiet_ms:g} ms"
        if f == Fault.OSCILLATION and self.osc is not None and self.osc.ms > self._osc_lim2:
            return (f"the cell still rings at {math.sqrt(self.osc.ms):.1f} N m RMS above "
                    f"{self.cfg.oscillation_above_hz:g} Hz (limit {self.cfg.oscillation_limit_nm:g})")
        if f == Fault.TELEMETRY and not telemetry_ok:
            return "telemetry still lost (restart the daemon: the run database is its record)"
        return None

    def _control_refused_events(self, now: float, control_refused: tuple[int, str]) -> None:
        """An event for the first refused ControlRequest, then at most one a second (with the count since)."""
        n, reason = control_refused
        if n > self._refused_seen:
            self._refused_event_n += n - self._refused_seen
            self._refused_seen = n
            if now - self._refused_event_t >= 1.0:
                self.events.append((now, "warning", "control_refused",
                                    {"reason": reason, "refused": self._refused_event_n, "total": n}))
                self._refused_event_t = now
                self._refused_event_n = 0

    def command(self, u_controller: float) -> float:
        """The U to send: the controller's while RUNNING, else the safe value (stepped or ramped)."""
        if self.state == State.RUNNING and math.isfinite(u_controller):
            self._u_out = u_controller
            return u_controller
        target = self.safe_u
        u = self._u_out
        if not math.isfinite(u) or abs(u - target) <= self._ramp:
            u = target
        else:
            u = u - self._ramp if u > target else u + self._ramp
        self._u_out = u
        return u

    def drain_events(self) -> list[tuple[float, str, str, dict]]:
        ev, self.events = self.events, []
        return ev
