"""The daemon: the tick (tick.py) at a fixed rate on CAN (DESIGN §5) -- the bus is its source and sink.

Each tick:  wait for the deadline (timer) or the next TorqueCell frame (frame trigger)
            -> read: drain RX without blocking (newest of each message kept, every frame checked and counted)
               into the tick's Reading (sensor age, E2E counts, overruns, enable, dyno status ...)
            -> Tick.update: supervise -> step the controller (RUNNING only) -> the command
            -> write: send DynoCommand; push the tick's Sample to telemetry; every N ticks ControllerStatus,
               events, systemd READY / watchdog.
One thread; nothing here touches the disk (the logger process does) or logs per tick.
Overruns are counted by the schedule (rt/clock.py) and never caught up in a burst.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import can
import numpy as np

from vvdyno_rt.bus.codec import Codec

from vvdyno_rt.bus.rx import DrainStats, RxState, drain
from vvdyno_rt.config import Config
from vvdyno_rt.control.core import Controller
from vvdyno_rt.flags import FLAG_BUS_ERROR, State
from vvdyno_rt.runtime.clock import PeriodicSchedule
from vvdyno_rt.runtime.supervisor import Supervisor, cell_step_limits
from vvdyno_rt.runtime.tick import Reading, Tick


@dataclass
class LoopStats:
    ticks: int = 0
    cells: int = 0
    ticks_without_cell: int = 0
    bus_errors: int = 0
    telemetry_drops: int = 0
    last_bus_error: str = ""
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
        notifier=None,  # rt.sdnotify.SdNotifier or None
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
        self.sup = Supervisor(sup_cfg, self.dt, safe_u=cfg.controller.limits.safe_u, torque_sign=sn.torque_sign,
                              torque_offset_nm=sn.torque_offset_nm)
        self.core = Tick(self.ctl, self.sup, cfg.controller.limits.safe_u)
        self.reading = Reading()
        self.rx = RxState(codec, cell_step_limits(sup_cfg, cfg.rig.j_shaft_kgm2, cfg.rig.k_nm_per_u, self.dt))
        self.drain_stats = DrainStats()
        self.push_sample = push_sample
        self.push_frame = push_frame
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

    def _send(self, msg: can.Message) -> bool:
        try:
            self.bus.send(msg)
        except (can.CanError, OSError, ValueError) as e:
            self.stats.bus_errors += 1
            self.stats.last_bus_error = f"{type(e).__name__}: {e}"
            return False
        if self.push_frame is not None:
            self.push_frame(msg, False)
        return True

    # ------------------------------------------------------------------ one tick (clock injected)
    def start(self, t0_ns: int) -> None:
        """Reset the per-run state; t0_ns is the run's time zero (CLOCK_MONOTONIC on the rig)."""
        self.t0_ns = t0_ns
        self._w = self._t_meas = 0.0
        self._last_cell_ns = -(1 << 62)
        self._tick = -1
        self._prev_wake = t0_ns
        self._last_status_ns = 0
        self._cell_seq_seen = 0
        self._bus_error_this_tick = False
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
        handler = self.rx
        if self.push_frame is not None:
            pf, rx = self.push_frame, self.rx

            def handler(msg, _rx=rx, _pf=pf):  # noqa: ANN001 - the raw log sees every received frame
                _pf(msg, True)
                _rx(msg)
        self.handler = handler

    def tick(self, now: int, skipped: int = 0, late_ns: int = 0, consecutive_overruns: int = 0) -> State:
        """Read -> update -> write for one period that started at `now` (ns). Pure of clocks: time comes in
        (but for the late-send check and the compute time, which run() enables)."""
        cfg = self.cfg
        sup, rx, codec, stats, core = self.sup, self.rx, self.codec, self.stats, self.core
        self._tick += 1 + skipped
        tick = self._tick
        t_s = (now - self.t0_ns) * 1e-9
        bus_ok = True
        # ------------------------------------------------------------ read (the bus into the Reading)
        try:
            drain(self.bus, self.handler, cfg.can.drain_max_frames, stats=self.drain_stats)
        except (can.CanError, OSError, ValueError) as e:
            bus_ok = False
            stats.bus_errors += 1
            stats.last_bus_error = f"{type(e).__name__}: {e}"
        r = self.reading
        if rx.cell_seq != self._cell_seq_seen:
            self._cell_seq_seen = rx.cell_seq
            r.w, r.t_meas = rx.cell
            self._last_cell_ns = now
            stats.cells += 1
            r.cell_new = True
        else:
            stats.ticks_without_cell += 1
            r.cell_new = False
        ds = rx.dyno_status
        r.dp = ds.dp_pa if ds is not None else cfg.rig.dp_nominal_pa
        cr = rx.control_request
        if self.stop_requested and sup.state != State.STOPPING:
            sup.stop(t_s, self.stop_reason or "stop")
        e2e_total = 0
        for chk in codec.checkers.values():
            st_ = chk.stats
            e2e_total += st_.bad_crc + st_.repeated_counter + st_.second_sender + st_.bad_dlc
        r.sensor_age_s = (now - self._last_cell_ns) * 1e-9
        r.e2e_errors_total = e2e_total
        r.bus_ok = bus_ok and not self._bus_error_this_tick
        r.consecutive_overruns = consecutive_overruns
        if self._gap_by_clock:
            # timer mode: the gap is what the clock says since the last tick, also when the loop stopped between
            # the schedule's wake-up and this tick's clock read (a SIGSTOP there left skipped = 0 while 20 ms
            # passed: CI run of 2026-12-16 sent a RUNNING command after the gap)
            gap = (now - self._prev_wake) // self.period_ns - 1
            r.stalled_periods = gap if gap > skipped else skipped
        else:
            r.stalled_periods = skipped
        r.dyno_fault_bits = ds.fault_bits if ds is not None else 0
        r.foreign_commands = rx.dyno_command_seq  # we never receive our own: any is a second controller
        r.enable = bool(cr.enable) if cr is not None else False
        r.enable_seq = rx.control_request_seq  # the enable expires unless refreshed (enable_timeout_ms)
        r.reset = rx.take_reset()
        r.telemetry_ok = self._telemetry_ok
        r.telemetry_detail = self._telemetry_detail
        r.cell_status_bad = rx.cell_status_bad
        r.cell_status_bits = rx.cell_status_bits
        r.cell_step_bad = rx.cell_step_bad
        r.cell_sequence_bad = rx.cell_sequence_errors()
        r.control_refused = rx.control_refused  # authentication / freshness refusals: events only
        self._bus_error_this_tick = False
        # ------------------------------------------------------------ update (the same tick as sim and replay)
        self._wake_ns = now
        u = core.update(t_s, r, self._late_ms if self._late_send_ns else None)
        state, running = core.state, core.running
        # ------------------------------------------------------------ write
        extra = 0
        cmd = codec.encode_dyno_command(u, running)
        if not self._send(cmd):
            extra = FLAG_BUS_ERROR
            self._bus_error_this_tick = True
        self.last_command = cmd
        if tick % cfg.loop.status_every_n == 0 or (not running and now - self._last_status_ns > 10_000_000):
            self._last_status_ns = now
            if self._telemetry_ok and self.telemetry_alive is not None and not self.telemetry_alive():
                self._telemetry_ok = False
                self._telemetry_detail = {"reason": "logger process died"}
            last = self.ctl.last
            self._send(codec.encode_controller_status(last.w_v, last.t_veh_hat, int(state), int(sup.fault)))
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
        bus, stats = self.bus, self.stats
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
        handler = self.handler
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
                        msg = bus.recv(left)
                    except (can.CanError, OSError, ValueError) as e:
                        msg = None
                        stats.bus_errors += 1
                        stats.last_bus_error = f"{type(e).__name__}: {e}"
                        self._bus_error_this_tick = True
                        time.sleep(self.dt)
                    if msg is not None:
                        handler(msg)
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
        last = self.codec.encode_dyno_command(sup.command(self.cfg.controller.limits.safe_u), False)
        self._send(last)
        self.last_command = last
        for ev in sup.drain_events():
            self._event(*ev)
        return self.summary(sched)

    def summary(self, sched: PeriodicSchedule | None = None) -> dict:
        st = self.stats
        out = {
            "ticks": st.ticks,
            "cells": st.cells,
            "ticks_without_cell": st.ticks_without_cell,
            "bus_errors": st.bus_errors,
            "last_bus_error": st.last_bus_error,
            "telemetry_drops": st.telemetry_drops,
            "final_state": self.sup.state.name,
            "fault": self.sup.fault.name,
            "tare": self.sup.tare_summary(),
            "rx": self.codec.rx_stats().as_dict(),
            "drain": self.drain_stats.as_dict(),
            **st.timing(),
        }
        if sched is not None:
            out.update({f"schedule_{k}": v for k, v in sched.stats().items()})
            out["overruns"] = sched.overruns
        return out
