"""The safety state machine (DESIGN §6). Pure: time comes in as an argument, events go out as a list.

    WAIT_SENSORS -> READY -> RUNNING -> FAULT (latched until reset) ;  STOPPING on SIGTERM (final)

WAIT_SENSORS  until the torque cell is fresh (and the dyno status, when required) for `fresh_ticks` ticks
READY         sensors fresh, dyno held at the safe command; a fresh enable (ControlRequest or --autostart) -> RUNNING
RUNNING       the controller's command goes out; enable dropped, or not refreshed for enable_timeout_ms -> READY
FAULT         any fault: stale torque cell, E2E errors above the limit, overspeed, torque out of range,
              non-finite values, saturation held too long, bus error / interface down, repeated overruns or one long stall,
              dyno drive fault bits, a second controller sending DynoCommand. The command goes to the safe value (at once, or ramped). Latched:
              only a reset request (rising edge) leaves it, back to WAIT_SENSORS -- accepted only when the fault's
              cause has cleared and |w| < reset_max_speed_rpm (cause_cleared); a refused reset is an event.

ControlRequests are authenticated in the codec (bus/codec.py ControlAuth); the ones it refused are reported
here as rate-limited "control_refused" events (they never change the state).
STOPPING      shutdown: safe command, nothing leaves it.
"""

from __future__ import annotations

import math
from enum import IntEnum

from .config import SupervisorConfig
from .units import RPM_RAD_S


class State(IntEnum):
    WAIT_SENSORS = 0
    READY = 1
    RUNNING = 2
    FAULT = 3
    STOPPING = 4


class Fault(IntEnum):
    NONE = 0
    STALE_SENSOR = 1
    E2E = 2
    OVERSPEED = 3
    TORQUE_RANGE = 4
    NONFINITE = 5
    SATURATION = 6
    BUS = 7
    OVERRUN = 8
    DYNO_FAULT = 9
    SECOND_CONTROLLER = 10  # another node sends DynoCommand on our bus
    TELEMETRY = 11  # the logger process died, or the run database could not be written (disk full, I/O error)
    CELL_IMPLAUSIBLE = 12  # torque-cell status bits, a step no shaft can make, repeated or back-in-time frames


class Supervisor:
    def __init__(self, cfg: SupervisorConfig, dt: float, safe_u: float = 0.0, fresh_ticks: int = 10):
        self.cfg = cfg
        self.dt = dt
        self.safe_u = safe_u
        self.stale_s = cfg.stale_ms / 1000.0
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
        self._e2e_bucket = 0.0
        self._e2e_leak = cfg.e2e_error_limit / cfg.e2e_window_s * dt
        self._e2e_seen = 0
        self._foreign_seen = 0
        self._reset_prev = False
        self._u_out = safe_u
        self._ramp = (cfg.safe_ramp_per_s * dt) if cfg.safe_ramp_per_s else math.inf
        self.started = False  # True on the tick RUNNING is entered (the loop resets the controller bumplessly)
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
    def update(
        self,
        now: float,
        *,
        sensor_age_s: float,
        w: float,
        t_meas: float,
        e2e_errors_total: int = 0,
        bus_ok: bool = True,
        consecutive_overruns: int = 0,
        stalled_periods: int = 0,
        saturated: bool = False,
        dyno_fault_bits: int = 0,
        foreign_commands: int = 0,
        enable: bool = False,
        reset: bool = False,
        enable_seq: int | None = None,
        control_refused: tuple[int, str] = (0, ""),
    ) -> State:
        """``enable`` is the newest accepted ControlRequest's enable bit and ``enable_seq`` the count of accepted
        ControlRequests: the enable is fresh for enable_timeout_ms after the request that carried it (without
        ``enable_seq`` every tick's ``enable`` counts as a new request). ``control_refused``: (requests the codec
        refused so far, the last reason)."""
        self.started = False
        st = self.state
        reset_edge = reset and not self._reset_prev
        self._reset_prev = reset
        if st == State.STOPPING:
            return st
        self._control_refused_events(now, control_refused)
        enable = self._enable_fresh(now, enable, enable_seq)
        if foreign_commands > self._foreign_seen:
            self._t_foreign = now
        if consecutive_overruns or stalled_periods:
            self._t_overrun = now
        # E2E errors: a leaky bucket of e2e_error_limit within e2e_window_s
        new_e2e = e2e_errors_total - self._e2e_seen
        self._e2e_seen = e2e_errors_total
        self._e2e_bucket = max(0.0, self._e2e_bucket + max(new_e2e, 0) - self._e2e_leak)
        fresh = sensor_age_s <= self.stale_s
        if st == State.FAULT:
            self._foreign_seen = foreign_commands  # a reset is judged on the frames after it (reset_quiet_ms)
            why = self.cause_cleared(now, fresh=fresh, w=w, t_meas=t_meas, bus_ok=bus_ok,
                                     dyno_fault_bits=dyno_fault_bits) if reset_edge else None
            if reset_edge and why is not None:
                self.events.append((now, "warning", "reset_refused", {"fault": self.fault.name, "reason": why}))
            elif reset_edge:
                self.events.append((now, "info", "reset", {"fault": self.fault.name}))
                self.fault = Fault.NONE
                self.fault_detail = {}
                self._fresh = 0
                self._sat_s = 0.0
                self._e2e_bucket = 0.0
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
        elif self._e2e_bucket > self.cfg.e2e_error_limit:
            self.trip(now, Fault.E2E, errors_total=e2e_errors_total)
        elif st != State.WAIT_SENSORS and not fresh:
            self.trip(now, Fault.STALE_SENSOR, age_ms=round(sensor_age_s * 1000.0, 3))
        elif fresh and not (math.isfinite(w) and math.isfinite(t_meas)):
            self.trip(now, Fault.NONFINITE)
        elif fresh and abs(w) > self.overspeed:
            self.trip(now, Fault.OVERSPEED, w_rpm=round(w / RPM_RAD_S, 1))
        elif fresh and abs(t_meas) > self.torque_limit:
            self.trip(now, Fault.TORQUE_RANGE, t_meas_nm=round(t_meas, 2))
        elif dyno_fault_bits and st != State.WAIT_SENSORS:
            self.trip(now, Fault.DYNO_FAULT, bits=int(dyno_fault_bits))
        elif foreign_commands > self._foreign_seen:
            self.trip(now, Fault.SECOND_CONTROLLER, frames=int(foreign_commands))
        self._foreign_seen = foreign_commands
        if self.state == State.FAULT:
            return self.state
        if st == State.RUNNING:
            self._sat_s = self._sat_s + self.dt if saturated else 0.0
            if self._sat_s > self.cfg.saturation_hold_s:
                self.trip(now, Fault.SATURATION, held_s=round(self._sat_s, 3))
                return self.state
            if not (enable or self.autostart):
                if self._enable_expired:
                    self.events.append((now, "warning", "enable_expired",
                                        {"age_ms": round((now - self._enable_t) * 1e3, 1),
                                         "timeout_ms": self.cfg.enable_timeout_ms}))
                self._to(now, State.READY, reason="enable_expired" if self._enable_expired else "disabled")
        elif st == State.WAIT_SENSORS:
            self._fresh = self._fresh + 1 if fresh else 0
            if self._fresh >= self.fresh_ticks:
                self._to(now, State.READY)
        elif st == State.READY:
            if enable or self.autostart:
                self._sat_s = 0.0
                self._to(now, State.RUNNING)
                self.started = True
        return self.state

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
                      dyno_fault_bits: int = 0) -> str | None:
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
            return f"dyno fault bits still set (0x{int(dyno_fault_bits):02X})"
        if f == Fault.SECOND_CONTROLLER and now - self._t_foreign < self.reset_quiet_s:
            return f"a foreign DynoCommand within the last {self.cfg.reset_quiet_ms:g} ms"
        if f == Fault.OVERRUN and now - self._t_overrun < self.reset_quiet_s:
            return f"an overrun or stall within the last {self.cfg.reset_quiet_ms:g} ms"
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
