"""The daemon: the tick (runtime/tick.py) at a fixed rate on CAN (docs/loop.md#the-tick) -- the bus is its source
and sink, through BusIO (runtime/busio.py) as the sim's plant is through PlantIO.

Each tick:  wait for the deadline (timer) or the next TorqueCell frame (frame trigger)
            -> read: BusIO.read (the bus into the tick's Reading), then what the loop knows itself (its gaps and
               overruns, the supervisor's stop, the telemetry's health)
            -> Tick.update: supervise -> step the controller (RUNNING only) -> the command
            -> write: BusIO.write_command; push the tick's Sample to telemetry; every N ticks ControllerStatus,
               events, systemd READY / watchdog.
One thread; nothing here touches the disk (the logger process does) or logs per tick.
Overruns are counted by the schedule (runtime/clock.py) and never caught up in a burst. Start-up and shutdown
around the loop (the logger, the bus, RT setup, the run's outcome) are runtime/lifecycle.py's.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import can
import numpy as np

from vvdyno_rt.bus.codec import Codec
from vvdyno_rt.bus.rx import RxState
from vvdyno_rt.config import Config
from vvdyno_rt.control.core import Controller
from vvdyno_rt.flags import FLAG_BUS_ERROR, State
from vvdyno_rt.runtime.busio import BUS_ERRORS, BusIO
from vvdyno_rt.runtime.clock import PeriodicSchedule
from vvdyno_rt.runtime.supervisor import Supervisor, cell_step_limits, drive_stale_limit_ms
from vvdyno_rt.runtime.tick import Reading, Tick


@dataclass
class LoopStats:
    ticks: int = 0
    telemetry_drops: int = 0
    lateness_us: list[float] = field(default_factory=list, repr=False)
    compute_us: list[float] = field(default_factory=list, repr=False)

    def timing(self) -> dict:
        late = np.asarray(self.lateness_us) if self.lateness_us else np.zeros(1)
        comp = np.asarray(self.compute_us) if self.compute_us else np.zeros(1)
        return {
            "period_jitter_p50_us": float(np.percentile(late, 50)),
            "period_jitter_p99_us": float(np.percentile(late, 99)),
            "period_jitter_p999_us": float(np.percentile(late, 99.9)),
            "period_jitter_max_us": float(late.max()),
            "compute_p50_us": float(np.percentile(comp, 50)),
            "compute_p99_us": float(np.percentile(comp, 99)),
            "compute_max_us": float(comp.max()),
        }


class Daemon:
    """Runs the controller on a bus. The bus, codec, telemetry sink and notifier are handed in."""

    def __init__(
        self,
        cfg: Config,
        bus: can.BusABC,
        codec: Codec,
        *,
        push_sample=None,  # callable(tuple) -> bool, e.g. LoggerProcess.push_sample
        push_frame=None,  # callable(can.Message, is_rx) -> bool, for the raw CAN log
        push_event=None,  # callable(t_s, level, event, detail) -> bool
        log_event=None,  # callable(t_s, level, event, detail): the supervisor's events to the journal (rare)
        telemetry_alive=None,  # callable() -> bool, e.g. LoggerProcess.is_alive; polled every status period
        notifier=None,  # runtime.sdnotify.SdNotifier or None
        autostart: bool | None = None,
        trigger: str | None = None,
        max_lateness_samples: int = 2_000_000,
        controller=None,  # commissioning (run --excitation): identify's Excitation in the tick instead of the Controller
    ):
        self.cfg = cfg
        self.bus = bus
        self.codec = codec
        self.dt = cfg.loop.dt_s
        self.period_ns = int(round(self.dt * 1e9))
        self.trigger = trigger or cfg.loop.trigger
        self.ctl = Controller.from_config(cfg) if controller is None else controller
        sup_cfg = cfg.supervisor.model_copy()
        if autostart is not None:
            sup_cfg.autostart = autostart
        sn = cfg.controller.sensors
        self.drive_stale_ms = drive_stale_limit_ms(sup_cfg, codec.drive_status_message.cycle_time)
        self.sup = Supervisor(sup_cfg, self.dt, safe_u=cfg.controller.limits.safe_u, torque_sign=sn.torque_sign,
                              torque_offset_nm=sn.torque_offset_nm, drive_stale_s=self.drive_stale_ms / 1000.0)
        self.core = Tick(self.ctl, self.sup, cfg.controller.limits.safe_u)
        self.reading = Reading()
        self.rx = RxState(codec, cell_step_limits(sup_cfg, cfg.rig.j_shaft_kgm2, cfg.rig.k_nm_per_u, self.dt))
        self.io = BusIO(bus, codec, self.rx, dp_nominal_pa=cfg.rig.dp_nominal_pa,
                        drain_max_frames=cfg.can.drain_max_frames, push_frame=push_frame)
        self.push_sample = push_sample
        self.push_event = push_event
        self.log_event = log_event
        self.telemetry_alive = telemetry_alive
        self.notifier = notifier
        self.stats = LoopStats()
        self._max_samples = max_lateness_samples
        self.stop_requested = False
        self.stop_reason = ""
        self.ready_sent = False
        self.last_command: can.Message | None = None
        self.t0_ns = 0

    # signal handlers call this; the loop finishes its tick and stops
    def request_stop(self, reason: str = "SIGTERM") -> None:
        self.stop_requested = True
        self.stop_reason = reason

    def _event(self, t: float, level: str, event: str, detail: dict) -> None:
        if self.push_event is not None:
            self.push_event(t, level, event, detail)
        if self.log_event is not None:
            self.log_event(t, level, event, detail)

    # ------------------------------------------------------------------ one tick (clock injected)
    def start(self, t0_ns: int) -> None:
        """Reset the per-run state; t0_ns is the run's time zero (CLOCK_MONOTONIC on the rig)."""
        self.t0_ns = t0_ns
        self._tick = -1
        self._prev_wake = t0_ns
        self._last_status_ns = 0
        self._telemetry_ok = True
        self._telemetry_detail: dict | None = None
        # systemd watchdog: a ping every WatchdogSec / 2, sent only from a healthy tick; a due ping that meets an
        # overrun or a bus error goes out on the next healthy tick (not a whole period later, which would
        # reach WatchdogSec after one unlucky overrun)
        self._watchdog_ns = 0
        self._last_dog_ns = t0_ns
        n = self.notifier
        if n is not None and n.watchdog_interval_s():
            self._watchdog_ns = max(int(self.dt * 1e9), int(n.watchdog_interval_s() / 2 * 1e9))

    def tick(self, now: int, skipped: int = 0, late_ns: int = 0, consecutive_overruns: int = 0) -> State:
        """Read -> update -> write for one period that started at `now` (ns). Pure of clocks: time comes in
        (but for the late-send check and the compute time, which run() enables)."""
        cfg = self.cfg
        sup, io, stats, core = self.sup, self.io, self.stats, self.core
        self._tick += 1 + skipped
        tick = self._tick
        t_s = (now - self.t0_ns) * 1e-9
        # ------------------------------------------------------------ read (the bus, then the loop's own facts)
        r = io.read(now, self.reading)
        bus_ok = io.drain_ok  # the watchdog is pinged only from a tick whose bus read went through
        if self.stop_requested and sup.state != State.STOPPING:
            sup.stop(t_s, self.stop_reason or "stop")
        r.consecutive_overruns = consecutive_overruns
        if self._gap_by_clock:
            # timer mode: the gap is what the clock says since the last tick, also when the loop stopped between
            # the schedule's wake-up and this tick's clock read (a SIGSTOP there left skipped = 0 while 20 ms
            # passed: seen in CI on 2026-12-16, it sent a RUNNING command after the gap)
            gap = (now - self._prev_wake) // self.period_ns - 1
            r.stalled_periods = gap if gap > skipped else skipped
        else:
            r.stalled_periods = skipped
        r.telemetry_ok = self._telemetry_ok
        r.telemetry_detail = self._telemetry_detail
        # ------------------------------------------------------------ update (the same tick as sim and replay)
        self._wake_ns = now
        u = core.update(t_s, r, self._late_ms if self._late_send_ns else None)
        state, running = core.state, core.running
        # ------------------------------------------------------------ write
        cmd, sent = io.write_command(u, running)
        extra = 0 if sent else FLAG_BUS_ERROR
        self.last_command = cmd
        if tick % cfg.loop.status_every_n == 0 or (not running and now - self._last_status_ns > 10_000_000):
            self._last_status_ns = now
            if self._telemetry_ok and self.telemetry_alive is not None and not self.telemetry_alive():
                self._telemetry_ok = False
                self._telemetry_detail = {"reason": "logger process died"}
            last = self.ctl.last
            io.write_status(last.w_v, last.t_veh_hat, int(state), int(sup.fault))
            for ev in sup.drain_events():
                self._event(*ev)
            # READY=1 once the cell was fresh (WAIT_SENSORS left): also when a fault came right after, so systemd
            # sees the daemon up (and in FAULT, in the journal and on the bus) instead of a start timeout
            if not self.ready_sent and state in (State.READY, State.RUNNING, State.FAULT) and self.notifier is not None:
                self.notifier.ready(f"state {state.name}")
                self.ready_sent = True
        if (self._watchdog_ns and now - self._last_dog_ns >= self._watchdog_ns and consecutive_overruns == 0
                and bus_ok):
            self._last_dog_ns = now
            self.notifier.watchdog()
        comp_us = (time.monotonic_ns() - now) * 1e-3 if self._measure_compute else 0.0
        period_us = (now - self._prev_wake) * 1e-3
        self._prev_wake = now
        if len(stats.lateness_us) < self._max_samples:
            stats.lateness_us.append(late_ns * 1e-3)
            stats.compute_us.append(comp_us)
        stats.ticks += 1
        ps = self.push_sample
        if ps is not None and not ps(core.sample(tick, t_s, period_us, comp_us, extra)):
            stats.telemetry_drops += 1
            if self._telemetry_ok:  # the ring is full: the logger is not keeping up (or gone): samples are lost
                self._telemetry_ok = False
                self._telemetry_detail = {"reason": "telemetry ring full", "tick": tick}
        return state

    def _late_ms(self) -> float | None:
        """The tick's late-send check (timer mode): how late the command would go out after this tick's wake-up,
        when that is gap_safe_periods or more (a bound method, not a closure per tick: nothing allocated at 1 kHz)."""
        late_ns = time.monotonic_ns() - self._wake_ns
        return late_ns * 1e-6 if late_ns >= self._late_send_ns else None

    _measure_compute = True
    _wake_ns = 0
    _late_send_ns = 0  # run() sets it: a tick this late after its wake-up before the step sends the safe command
    _gap_by_clock = False  # run() sets it in timer mode: a loop gap is also measured from tick to tick (tick())

    # ------------------------------------------------------------------ the loop
    def run(self, duration_s: float | None = None) -> dict:
        cfg = self.cfg
        sched = PeriodicSchedule(self.period_ns, int(cfg.loop.spin_us * 1000))
        clock = time.monotonic_ns
        t0 = clock()
        self.start(t0)
        end_ns = t0 + int(duration_s * 1e9) if duration_s else None
        sched.start(t0)
        frame_trigger = self.trigger == "frame"
        recv_timeout_ns = int(cfg.supervisor.stale_ms * 1e6)
        if not frame_trigger:  # the torque cell is the clock in frame mode: its gaps are staleness
            self._late_send_ns = cfg.supervisor.gap_safe_periods * self.period_ns
            self._gap_by_clock = True
        else:  # ... and the drive status's age is counted in its ticks (BusIO.drive_age_tick_s)
            self.io.drive_age_tick_s = self.dt
        io = self.io
        tick = self.tick
        while True:
            if frame_trigger:  # the torque cell is the clock: step on each new complete pair (or on staleness)
                seq0 = self.rx.cell_seq
                deadline = clock() + recv_timeout_ns
                while self.rx.cell_seq == seq0:
                    left = (deadline - clock()) * 1e-9
                    if left <= 0.0 or self.stop_requested:
                        break
                    try:
                        io.recv_into_state(left)
                    except BUS_ERRORS:
                        time.sleep(self.dt)
                now = clock()
                state = tick(now)
            else:
                late = sched.wait()
                now = clock()
                state = tick(now, sched.last_skipped, late, sched.consecutive_overruns)
            if state == State.STOPPING:
                break
            if end_ns is not None and now >= end_ns:
                self.request_stop("duration")
        return self.finish(sched)

    def finish(self, sched: PeriodicSchedule | None = None) -> dict:
        """One last safe command (the supervisor is STOPPING: safe U, enable off); the summary."""
        sup = self.sup
        if sup.state != State.STOPPING:
            sup.stop((time.monotonic_ns() - self.t0_ns) * 1e-9, self.stop_reason or "stop")
        last, _ = self.io.write_command(sup.command(self.cfg.controller.limits.safe_u), False)
        self.last_command = last
        for ev in sup.drain_events():
            self._event(*ev)
        return self.summary(sched)

    def summary(self, sched: PeriodicSchedule | None = None) -> dict:
        st = self.stats
        out = {
            "ticks": st.ticks,
            "cells": self.io.cells,
            "ticks_without_cell": self.io.ticks_without_cell,
            "bus_errors": self.io.errors,
            "last_bus_error": self.io.last_error,
            "telemetry_drops": st.telemetry_drops,
            "final_state": self.sup.state.name,
            "fault": self.sup.fault.name,
            "tare": self.sup.tare_summary(),
            "rx": self.codec.rx_stats().as_dict(),
            "drain": self.io.drain_stats.as_dict(),
            **st.timing(),
        }
        if sched is not None:
            out.update({f"schedule_{k}": v for k, v in sched.stats().items()})
            out["overruns"] = sched.overruns
        return out
