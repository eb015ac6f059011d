"""The daemon's lifecycle around its loop: configure -> activate -> run -> shut down (docs/loop.md#the-tick).

    configure   the run's meta (config, version, mode, bus) -- nothing opened yet; the command line's checks
                (the config, paths and free space, the design, the excitation plan) come before, in cli/run.py
    activate    the logger process and its run database first (no bus, no command before the run database
                exists), then the codec and the bus, the Daemon, SIGTERM/SIGINT as its stop, RT setup;
                a failure here is an exit code (1) with the reason on stderr, nothing left running
    run         the loop (Daemon.run) until --duration, a signal, or STOPPING
    shut down   systemd STOPPING, the bus closed, RT undone, the logger stopped, the run's outcome and summary
                into the run database, the database settled to one file

`vvdyno-rt run` is this class and its verdict; the same order holds for every daemon this package starts.
"""

from __future__ import annotations

import datetime as _dt
import signal
import sqlite3
import sys

from vvdyno_rt import __version__
from vvdyno_rt.config import Config, dump_yaml
from vvdyno_rt.runtime import rtsetup
from vvdyno_rt.runtime.daemon import Daemon
from vvdyno_rt.runtime.sdnotify import SdNotifier

EXIT_FAULT = 3  # the run ended with a latched fault (its name in the journal's stop line and in meta.outcome)
LOGGER_READY_S = 60.0  # the logger process's start (imports) and the database's creation; ~1 s on a PC


class Lifecycle:
    """One daemon run. `log` is the structlog logger of the journal; `command` names the CLI in messages."""

    def __init__(self, cfg: Config, log, *, db_path: str | None, raw_log: str | None = None,
                 autostart: bool = False, trigger: str | None = None, excitation=None, rt: bool = True,
                 command: str = "run"):
        self.cfg, self.log, self.db_path, self.raw_log = cfg, log, db_path, raw_log
        self.autostart, self.trigger, self.excitation, self.use_rt = autostart, trigger, excitation, rt
        self.command = command
        self.meta: dict = {}
        self.logger = None
        self.bus = None
        self.codec = None
        self.daemon: Daemon | None = None
        self.rt = None
        self.notifier: SdNotifier | None = None
        self.first_fault: list[tuple[float, str, int]] = []
        self.summary: dict = {}

    # ------------------------------------------------------------------ configure
    def configure(self) -> dict:
        cfg = self.cfg
        self.meta = {"config_yaml": dump_yaml(cfg), "plant_yaml": "", "version": __version__,
                     "started_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(), "mode": "daemon",
                     "dt_s": repr(cfg.loop.dt_s), "bus": f"{cfg.can.interface}:{cfg.can.channel}",
                     "test_id": cfg.run.test_id, "operator": cfg.run.operator, "vehicle_id": cfg.run.vehicle_id}
        if self.excitation is not None:
            self.meta["mode"] = "daemon-identify"
            self.meta["excitation_json"] = self.excitation[1]
        return self.meta

    # ------------------------------------------------------------------ activate
    def _say(self, text: str) -> None:
        print(f"vvdyno-rt {self.command}: {text}", file=sys.stderr)

    def activate(self) -> int:
        """0, or the exit code (1) after saying why (the run database or the bus could not be opened)."""
        cfg, log, db_path = self.cfg, self.log, self.db_path
        if db_path:
            from vvdyno_rt.telemetry.logger import LoggerProcess

            self.logger = LoggerProcess(db_path, self.meta, self.raw_log, cpus=None)
            self.logger.start()
            why = self.logger.wait_ready(LOGGER_READY_S)
            if why is not None:
                self.logger.stop(timeout=5.0)
                self.logger = None
                self._say(f"run database {db_path}: {why}")
                log.error("run_database_failed", db=db_path, error=why)
                return 1
        from vvdyno_rt.bus.codec import Codec
        from vvdyno_rt.bus.factory import BusOpenError, open_bus

        self.codec = Codec(cfg.can)
        try:
            self.bus = open_bus(cfg.can)
        except BusOpenError as e:
            self._say(str(e))
            if self.logger is not None:
                self.logger.stop()
                self.logger = None
                from vvdyno_rt.telemetry.rundb import RunDB

                with RunDB(db_path, new=False) as db:
                    db.set_meta("outcome", "failed: the bus could not be opened")
            return 1
        try:
            self._start_daemon()
        except BaseException:
            self.shutdown()  # the bus closed and the logger stopped: nothing left running
            raise
        return 0

    def _start_daemon(self) -> None:
        cfg, log = self.cfg, self.log
        codec = self.codec
        self.notifier = SdNotifier()
        lg = self.logger
        self.daemon = Daemon(
            cfg, self.bus, codec,
            push_sample=lg.push_sample if lg else None,
            push_frame=lg.push_frame if (lg and self.raw_log) else None,
            push_event=lg.event if lg else None,
            log_event=self._log_event,
            telemetry_alive=lg.is_alive if lg else None,
            notifier=self.notifier,
            autostart=True if self.autostart else None,
            trigger=self.trigger,
            controller=self.excitation[0] if self.excitation is not None else None,
        )
        daemon = self.daemon
        signal.signal(signal.SIGTERM, lambda *_: daemon.request_stop("SIGTERM"))
        signal.signal(signal.SIGINT, lambda *_: daemon.request_stop("SIGINT"))
        if self.use_rt:
            lp = cfg.loop
            self.rt = rtsetup.apply(priority=lp.rt_priority, cpus=lp.cpu_affinity, lock_memory=lp.lock_memory,
                                    dma_latency=lp.cpu_dma_latency)
            log.info("rt_setup", granted=self.rt.report.granted, refused=self.rt.report.refused)
            if lg:
                lg.event(0.0, "info", "rt_setup", self.rt.report.as_dict())

    def _log_event(self, t, level, event, detail) -> None:  # noqa: ANN001
        # every supervisor event (state changes, faults, resets) as one JSON line in the journal
        if event == "fault" and not self.first_fault:
            self.first_fault.append((t, str(detail.get("fault")), int(detail.get("code", 0))))
        getattr(self.log, level, self.log.info)(event, t_s=round(t, 4), **detail)

    # ------------------------------------------------------------------ run
    def run(self, duration_s: float | None) -> dict:
        d = self.daemon
        self.log.info("start", bus=f"{self.cfg.can.interface}:{self.cfg.can.channel}", rate_hz=self.cfg.loop.rate_hz,
                      trigger=d.trigger, db=self.db_path, autostart=d.sup.autostart)
        self.notifier.status("starting")
        self.summary = d.run(duration_s)
        return self.summary

    # ------------------------------------------------------------------ shut down
    def shutdown(self) -> dict:
        """Always safe to call (also after a failed activate, or an exception in run). The summary, with the
        outcome and, when the run database could not be written, db_error."""
        from vvdyno_rt.bus.factory import close_bus

        summary, daemon = self.summary, self.daemon
        if self.notifier is not None:
            self.notifier.stopping()
        if self.bus is not None:
            close_bus(self.bus)
        if self.rt is not None:
            self.rt.close()
        logsum = self.logger.stop() if self.logger else None
        fault = summary.get("fault", "NONE") if summary else "NONE"
        outcome = f"stopped: {daemon.stop_reason or 'error'}" if daemon is not None else "failed: start-up"
        if fault != "NONE":
            outcome += f"; fault {fault} latched"
        if self.db_path and daemon is not None:
            from vvdyno_rt.telemetry.rundb import RunDB

            try:
                with RunDB(self.db_path, new=False) as db:
                    db.set_meta("t0_monotonic_ns", str(daemon.t0_ns))
                    db.set_meta("outcome", outcome)
                    db.set_meta("daemon_summary", summary)
                    db.set_meta("tare_json", summary.get("tare", {}))
                    if logsum is not None:
                        db.set_meta("logger_summary", logsum)
            except (sqlite3.Error, OSError) as e:  # disk full, I/O error: say so, and the exit says it too
                self.log.error("run_database_failed", db=self.db_path, error=repr(e), outcome=outcome)
                summary["db_error"] = repr(e)
        summary["outcome"] = outcome
        summary["fault"] = fault
        return summary

    def settle(self) -> None:
        """The logger has closed the run database: one file, no -wal/-shm beside it."""
        if self.db_path and self.daemon is not None:
            from vvdyno_rt.telemetry.rundb import settle

            settle(self.db_path)


def verdict(summary: dict, fault: str, first_fault: list, stop_reason: str, duration) -> tuple[str, int]:
    """(one line saying how the run ended, the exit code): a latched fault with its code and time (3); a run with
    --duration that never received a torque-cell frame (1: nothing was controlled); else completed (the
    duration) or stopped by a signal (0, the daemon's normal stop)."""
    if fault != "NONE":
        if first_fault:
            t, name, code = first_fault[0]
            return f"FAULT {name} (code {code}) at t = {t:.3f} s", EXIT_FAULT
        return f"FAULT {fault}", EXIT_FAULT
    ticks = summary.get("ticks") or 0
    if not summary.get("cells"):
        why = f"no torque-cell frame in {ticks} ticks: nothing was controlled (is the cell / emulator on this bus?)"
        return (f"stopped ({stop_reason}): {why}", 1) if stop_reason == "duration" else (f"stopped by {stop_reason}: {why}", 0)
    if stop_reason == "duration":
        return f"completed {duration:g} s without a fault", 0
    return f"stopped by {stop_reason} without a fault after {ticks} ticks", 0
