"""The daemon: the controller at a fixed rate on the CAN bus, supervised, with telemetry to a run database.

SIGTERM/SIGINT: one last safe DynoCommand, the logger drained and closed, exit 0. A bad config exits 2
before the bus is opened (nothing is sent); a bus that cannot be opened exits 1."""

from __future__ import annotations

import datetime as _dt
import signal
import sqlite3
import sys

from vvdyno_rt import __version__
from vvdyno_rt.bus.factory import close_bus
from vvdyno_rt.config import dump_yaml, unsafe_settings
from vvdyno_rt.logs import setup as log_setup
from vvdyno_rt.runtime import rtsetup
from vvdyno_rt.runtime.daemon import Daemon
from vvdyno_rt.runtime.sdnotify import SdNotifier
from vvdyno_rt.telemetry.rundb import RunDB
from vvdyno_rt.offline.sim import default_db_path
from vvdyno_rt.cli.common import add_config_options, load_controller, new_db_ok, print_json
from vvdyno_rt.cli.common import check_design, check_run_paths, positive_float
from vvdyno_rt.cli.common_bus import add_bus_options, bus_overrides, open_codec_and_bus

HELP = "run the real-time controller daemon on the CAN bus"
EXIT_FAULT = 3  # the run ended with a latched fault (its name in the journal's stop line and in meta.outcome)
LOGGER_READY_S = 60.0  # the logger process's start (imports) and the database's creation; ~1 s on a PC


def add_arguments(p) -> None:
    add_config_options(p)
    add_bus_options(p)
    p.add_argument("--autostart", action="store_true", help="enter RUNNING once sensors are fresh (no ControlRequest needed)")
    p.add_argument("--trigger", choices=["timer", "frame"], help="timer: fixed rate; frame: step on each TorqueCell frame")
    p.add_argument("--duration", type=positive_float, metavar="S", help="stop by itself after S seconds")
    p.add_argument("--db", metavar="PATH", help="run database (default runs/run-<utc>.sqlite)")
    p.add_argument("--db-dir", metavar="DIR",
                   help="a new run database DIR/run-<utc>.sqlite for each start (the systemd unit: restarts keep every run)")
    p.add_argument("--no-db", action="store_true", help="no run database (no logger process)")
    p.add_argument("--raw-log", metavar="PATH", help="raw CAN log through python-can's writers (.blf, .asc, ...)")
    p.add_argument("--no-rt", action="store_true", help="skip SCHED_FIFO / mlockall / affinity / cpu_dma_latency")
    p.add_argument("--excitation", metavar="PLAN.json",
                   help="commissioning: run identify's excitation (segment --segment of this plan, as `vvdyno-rt "
                        "identify --interface` writes it) in the controller's place, under the same supervisor")
    p.add_argument("--segment", type=int, default=0, metavar="N", help="with --excitation: which segment (default 0)")
    p.add_argument("--json", action="store_true", help="print the run summary as one JSON object at the end")


def run(args) -> int:
    log = log_setup()
    args.sets = list(args.sets) + bus_overrides(args)
    cfg = load_controller(args, codec=True)  # ConfigError (also a bad DBC / signal map) -> exit 2, nothing opened
    if cfg.can.interface == "virtual" and not getattr(args, "interface", None):
        # the embedded default: python-can's in-process bus, which no torque cell, drive or emulator can reach
        print("vvdyno-rt run: can.interface is 'virtual' (the default, an in-process bus no other node can reach): "
              "give --interface/--channel (socketcan can0 on a cell, remote ws://127.0.0.1:PORT/ for the relay) or "
              "set can: in the config", file=sys.stderr)
        return 2
    excitation = None
    if args.excitation:
        excitation = _excitation(cfg, args.excitation, args.segment)
        if excitation is None:
            return 2
    elif args.segment:
        print("vvdyno-rt run: --segment is for --excitation", file=sys.stderr)
        return 2
    for s in unsafe_settings(cfg) + (["--autostart: the daemon enters RUNNING without a ControlRequest"] if args.autostart else []):
        log.warning("unsafe_setting", setting=s)
    if args.db and args.db_dir:
        print("vvdyno-rt run: --db and --db-dir: give one", file=sys.stderr)
        return 2
    db_path = None if args.no_db else str(args.db or default_db_path("run", args.db_dir or "runs"))
    if db_path and not new_db_ok(db_path, "run"):
        return 2
    check_design(cfg)  # DesignError -> exit 2 before the logger and the bus
    check_run_paths(args, db_path, cfg.loop.rate_hz)  # InputError -> exit 2, nothing opened
    logger = None
    if db_path:
        from vvdyno_rt.telemetry.logger import LoggerProcess

        meta = {"config_yaml": dump_yaml(cfg), "plant_yaml": "", "version": __version__,
                "started_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(), "mode": "daemon",
                "dt_s": repr(cfg.loop.dt_s), "bus": f"{cfg.can.interface}:{cfg.can.channel}"}
        if excitation is not None:
            meta["mode"] = "daemon-identify"
            meta["excitation_json"] = excitation[1]
        logger = LoggerProcess(db_path, meta, args.raw_log, cpus=None)
        logger.start()
        # telemetry is part of the run: no bus, no command before the run database exists
        why = logger.wait_ready(LOGGER_READY_S)
        if why is not None:
            logger.stop(timeout=5.0)
            print(f"vvdyno-rt run: run database {db_path}: {why}", file=sys.stderr)
            log.error("run_database_failed", db=db_path, error=why)
            return 1
    codec, bus = open_codec_and_bus(cfg, "run")
    if bus is None:
        if logger is not None:
            logger.stop()
            with RunDB(db_path, new=False) as db:
                db.set_meta("outcome", "failed: the bus could not be opened")
        return 1
    notifier = SdNotifier()
    first_fault: list[tuple[float, str, int]] = []

    def log_event(t, level, event, detail):
        # every supervisor event (state changes, faults, resets) as one JSON line in the journal
        if event == "fault" and not first_fault:
            first_fault.append((t, str(detail.get("fault")), int(detail.get("code", 0))))
        getattr(log, level, log.info)(event, t_s=round(t, 4), **detail)

    rt = None
    daemon = None
    summary: dict = {}
    try:
        daemon = Daemon(
            cfg, bus, codec,
            push_sample=logger.push_sample if logger else None,
            push_frame=logger.push_frame if (logger and args.raw_log) else None,
            push_event=logger.event if logger else None,
            log_event=log_event,
            telemetry_alive=logger.is_alive if logger else None,
            notifier=notifier,
            autostart=True if args.autostart else None,
            trigger=args.trigger,
            controller=excitation[0] if excitation is not None else None,
        )
        signal.signal(signal.SIGTERM, lambda *_: daemon.request_stop("SIGTERM"))
        signal.signal(signal.SIGINT, lambda *_: daemon.request_stop("SIGINT"))
        if not args.no_rt:
            lp = cfg.loop
            rt = rtsetup.apply(priority=lp.rt_priority, cpus=lp.cpu_affinity, lock_memory=lp.lock_memory,
                               dma_latency=lp.cpu_dma_latency)
            log.info("rt_setup", granted=rt.report.granted, refused=rt.report.refused)
            if logger:
                logger.event(0.0, "info", "rt_setup", rt.report.as_dict())
        log.info("start", bus=f"{cfg.can.interface}:{cfg.can.channel}", rate_hz=cfg.loop.rate_hz,
                 trigger=daemon.trigger, db=db_path, autostart=daemon.sup.autostart)
        notifier.status("starting")
        summary = daemon.run(args.duration)
    finally:
        notifier.stopping()
        close_bus(bus)
        if rt is not None:
            rt.close()
        logsum = logger.stop() if logger else None
        fault = summary.get("fault", "NONE") if summary else "NONE"
        outcome = f"stopped: {daemon.stop_reason or 'error'}" if daemon is not None else "failed: start-up"
        if fault != "NONE":
            outcome += f"; fault {fault} latched"
        if db_path and daemon is not None:
            try:
                with RunDB(db_path, new=False) as db:
                    db.set_meta("t0_monotonic_ns", str(daemon.t0_ns))
                    db.set_meta("outcome", outcome)
                    db.set_meta("daemon_summary", summary)
                    db.set_meta("tare_json", summary.get("tare", {}))
                    if logsum is not None:
                        db.set_meta("logger_summary", logsum)
            except (sqlite3.Error, OSError) as e:  # disk full, I/O error: say so, and the exit says it too
                log.error("run_database_failed", db=db_path, error=repr(e), outcome=outcome)
                summary["db_error"] = repr(e)
    summary["db"] = db_path
    summary["stop_reason"] = daemon.stop_reason
    summary["outcome"] = outcome
    verdict, rc = _verdict(summary, fault, first_fault, daemon.stop_reason, args.duration)
    summary["verdict"] = verdict
    log.info("stop", reason=daemon.stop_reason, ticks=summary.get("ticks"), overruns=summary.get("overruns"),
             final_state=summary.get("final_state"), fault=fault, outcome=outcome, verdict=verdict)
    if db_path and daemon is not None:
        from vvdyno_rt.telemetry.rundb import settle

        settle(db_path)  # the logger has closed it: one file, no -wal/-shm beside it
    if args.json:
        print_json(summary)
    if sys.stderr.isatty():  # a person at a terminal: the verdict in words, last (the journal has it in `stop`)
        print(f"run: {verdict}", file=sys.stderr)
    return 1 if rc == 0 and "db_error" in summary else rc


def _excitation(cfg, path: str, segment: int):
    """(identify's Excitation for segment N of the plan in PATH, the segment as JSON), or None after saying on stderr
    what is wrong with the file or the segment (exit 2: nothing opened)."""
    import json

    from vvdyno_rt.procedures import identify as ident

    try:
        with open(path, encoding="utf-8") as f:
            text = f.read(1 << 20)
        p = ident.Plan.from_json(text)
        ident.check_plan(cfg, p)
    except OSError as e:
        print(f"vvdyno-rt run: --excitation {path}: {e.strerror or e}", file=sys.stderr)
        return None
    except ident.IdentifyError as e:
        print(f"vvdyno-rt run: --excitation {path}: {e}", file=sys.stderr)
        return None
    if not 0 <= segment < len(p.segments):
        print(f"vvdyno-rt run: --segment {segment}: the plan in {path} has segments 0..{len(p.segments) - 1}",
              file=sys.stderr)
        return None
    seg = p.segments[segment]
    return ident.Excitation(cfg, p, seg), json.dumps({"segment": segment, **seg.__dict__})


def _verdict(summary: dict, fault: str, first_fault: list, stop_reason: str, duration) -> tuple[str, int]:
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
