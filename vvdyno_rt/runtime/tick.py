"""One tick, the same in every mode: read -> supervise -> control -> command -> record.

    a source's Reading -> Supervisor.step -> Controller.step (RUNNING only) -> Supervisor.command -> U, enable
                       -> the sink writes the command; Tick.sample() is the tick's rundb.Sample
Every mode runs this one: the daemon (runtime/daemon.py: the bus is its source and sink), the offline sim and verify
(sim.py PlantIO: the plant model), the golden replay (replay.py: a recorded CAN log, with the recorded
supervisor decisions in place of the live supervisor). A fix here (a stall, a fault, a flag) reaches them all.
No clock and no I/O: time comes in as t_s; the daemon's late-send check comes in as a callable.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

from vvdyno_rt.control.core import Controller, Step
from vvdyno_rt.flags import FLAG_NO_NEW_CELL, FLAG_OVERRUN, FLAG_RESONANCE_FALLBACK, SATURATED, State
from vvdyno_rt.telemetry.rundb import Sample

_NAN = math.nan
_new = tuple.__new__  # Sample(...) without the generated __new__'s frame: the sim builds one per tick
_NO_TRUTH = (_NAN, _NAN, _NAN, _NAN, _NAN)
_RUNNING = State.RUNNING


@dataclass(slots=True)
class Reading:
    """What a source measured for one tick, and what the supervisor judges it by. The defaults are a healthy
    source (offline: fresh sensors, no bus, no errors); the daemon fills each from its bus and its schedule."""

    w: float = 0.0  # shaft speed [rad/s], newest torque-cell sample
    t_meas: float = 0.0  # measured torque [N*m], raw (sign and offset applied by the controller)
    dp: float = 0.0  # pump pressure difference [Pa]
    cell_new: bool = True  # a new torque-cell sample this tick (else the held one)
    sensor_age_s: float = 0.0  # since the newest torque-cell sample
    drive_age_s: float = 0.0  # since the newest drive status (DynoStatus); inf: none yet
    e2e_errors_total: int = 0
    bus_ok: bool = True
    consecutive_overruns: int = 0
    stalled_periods: int = 0  # periods skipped before this tick
    saturated: bool = False  # the controller's last command was clamped (set by the Tick)
    dyno_fault_bits: int = 0
    foreign_commands: int = 0  # DynoCommands from another sender
    enable: bool = False
    enable_seq: int | None = None  # accepted ControlRequests so far (None: every tick's enable is a request)
    reset: bool = False
    telemetry_ok: bool = True
    telemetry_detail: dict | None = None
    cell_status_bad: int = 0
    cell_status_bits: int = 0
    cell_step_bad: int = 0
    cell_sequence_bad: int = 0
    control_refused: tuple[int, str] = (0, "")


class SupervisorLike(Protocol):
    """The live Supervisor, or the replay's recorded decisions."""

    state: State
    started: bool
    resumed: bool
    tare_offset_nm: float | None  # the torque cell's tared zero, once taken (None: the configured offset)

    def step(self, now: float, r: Reading) -> State: ...

    def late(self, now: float, late_ms: float) -> None: ...

    def command(self, u_controller: float) -> float: ...


class Tick:
    """The controller and its supervisor, stepped together. After update(): u, running (the command's enable),
    state, flags, step (the controller's Step, or None when it did not run)."""

    __slots__ = ("ctl", "sup", "safe_u", "u", "running", "state", "flags", "step", "_r")

    def __init__(self, ctl: Controller, sup: SupervisorLike, safe_u: float):
        self.ctl, self.sup, self.safe_u = ctl, sup, safe_u
        self.u = safe_u
        self.running = False
        self.state = sup.state
        self.flags = 0
        self.step: Step | None = None
        self._r = Reading()

    def update(self, t_s: float, r: Reading, late_ms: Callable[[], float | None] | None = None) -> float:
        """Supervise and control one period on the Reading; returns U (the enable is self.running). late_ms: the
        daemon's check just before the controller steps -- how late the command would go out, when too late."""
        ctl, sup = self.ctl, self.sup
        self._r = r
        r.saturated = (ctl.flags & SATURATED) != 0
        state = sup.step(t_s, r)
        if sup.started:
            off = sup.tare_offset_nm
            if off is not None:  # the cell's zero taken at rest before the first start (Supervisor.tare)
                ctl.t_offset = off
            ctl.reset(r.w, r.t_meas, r.dp, resume=sup.resumed)  # resumed: after a gap (the swashplate near where it was)
        flags = (0 if r.cell_new else FLAG_NO_NEW_CELL) | (FLAG_OVERRUN if r.stalled_periods else 0)
        running = state is _RUNNING
        if running and late_ms is not None:
            late = late_ms()
            if late is not None:
                # stopped or starved since the wake-up (SIGSTOP mid-tick): what the controller would compute now
                # must not be the first command after the gap; the safe one goes out, the controller resumes
                sup.late(t_s, late)
                state, running = sup.state, False
                flags |= FLAG_OVERRUN
        if running:
            s = ctl.step(r.w, r.t_meas, r.dp, r.cell_new)
            flags |= s.flags
            if s.flags & FLAG_RESONANCE_FALLBACK and ctl.guard_tripped_now:  # once: the resonance guard latched
                # (the flag first: identify's Excitation takes the controller's place and has no guard)
                ev = getattr(sup, "events", None)  # the live supervisor's event list (the replay has none)
                if ev is not None:
                    g = ctl.params.resonance_guard
                    ev.append((t_s, "warning", "resonance_fallback",
                               {"amplitude_nm": round(ctl.guard.trip_amplitude_nm, 3), "threshold_nm": g.amplitude_nm, "lobes": g.lobes,
                                "band_hz": list(g.band_hz), "pole_rad_s": g.pole_rad_s, "lambda_rad_s": g.lambda_rad_s}))
            u = sup.command(s.u)
        else:
            s = None
            u = sup.command(self.safe_u)
        self.u, self.running, self.state, self.flags, self.step = u, running, state, flags, s
        return u

    def sample(self, k: int, t_s: float, period_us: float, compute_us: float = _NAN, extra_flags: int = 0,
               truth: tuple[float, float, float, float, float] = _NO_TRUTH) -> Sample:
        """This tick's record (rundb.Sample): the controller's signals while RUNNING, the measurement otherwise."""
        r, s = self._r, self.step
        if s is not None:
            w_v, t_ff, u_ff, u_fb = s.w_v, s.t_ff, s.u_ff, s.u_fb
        else:
            w_v, t_ff, u_ff, u_fb = r.w, 0.0, 0.0, 0.0
        return _new(Sample, (k, t_s, r.w, w_v, r.t_meas, self.ctl.last.t_veh_hat, t_ff, u_ff, u_fb, self.u, r.dp,
                             int(self.state), self.flags | extra_flags, period_us, compute_us,
                             truth[0], truth[1], truth[2], truth[3], truth[4]))
