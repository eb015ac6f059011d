"""The daemon: the controller at a fixed rate on the CAN bus, supervised, with telemetry to a run database.

SIGTERM/SIGINT: one last safe DynoCommand, the logger drained and closed, exit 0. A bad config exits 2
before the bus is opened (nothing is sent); a bus that cannot be opened exits 1."""

from __future__ import annotations

import sys

from vvdyno_rt.config import unsafe_settings
from vvdyno_rt.logs import setup as log_setup
from vvdyno_rt.runtime.lifecycle import Lifecycle, verdict
from vvdyno_rt.offline.sim import default_db_path
from vvdyno_rt.cli.common import add_config_options, load_controller, new_db_ok, print_json
from vvdyno_rt.cli.common import check_design, check_run_paths, positive_float
from vvdyno_rt.cli.common_bus import add_bus_options, bus_overrides

HELP = "run the real-time controller daemon on the CAN bus"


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
    p.add_argument("--test-id", metavar="ID", help="the test's identity (run.test_id): meta, journal, report, exports")
    p.add_argument("--operator", metavar="NAME", help="who runs it (run.operator)")
    p.add_argument("--vehicle-id", metavar="ID", help="the vehicle under test (run.vehicle_id)")


def run(args) -> int:
    log = log_setup()
    args.sets = list(args.sets) + bus_overrides(args)
    cfg = load_controller(args, codec=True)  # ConfigError (also a bad DBC / signal map) -> exit 2, nothing opened
    cfg = with_run_identity(cfg, args)  # InputError naming the option -> exit 2
    log = log.bind(**cfg.run.given())  # every journal line of this run says which test it is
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
    lc = Lifecycle(cfg, log, db_path=db_path, raw_log=args.raw_log, autostart=args.autostart, trigger=args.trigger,
                   excitation=excitation, rt=not args.no_rt)
    lc.configure()
    rc = lc.activate()  # the logger and its run database, then the bus: a failure is exit 1, nothing left running
    if rc:
        return rc
    try:
        lc.run(args.duration)
    finally:
        summary = lc.shutdown()
    daemon = lc.daemon
    fault = summary["fault"]
    summary["db"] = db_path
    summary["stop_reason"] = daemon.stop_reason
    verdict_line, rc = verdict(summary, fault, lc.first_fault, daemon.stop_reason, args.duration)
    summary["verdict"] = verdict_line
    log.info("stop", reason=daemon.stop_reason, ticks=summary.get("ticks"), overruns=summary.get("overruns"),
             final_state=summary.get("final_state"), fault=fault, outcome=summary["outcome"], verdict=verdict_line)
    lc.settle()
    if args.json:
        print_json(summary)
    if sys.stderr.isatty():  # a person at a terminal: the verdict in words, last (the journal has it in `stop`)
        print(f"run: {verdict_line}", file=sys.stderr)
    return 1 if rc == 0 and "db_error" in summary else rc


_IDENTITY_OPTIONS = {"test_id": "--test-id", "operator": "--operator", "vehicle_id": "--vehicle-id"}


def with_run_identity(cfg, args):
    """cfg with --test-id / --operator / --vehicle-id over its run: section (taken as text, never as YAML: a test ID
    0012 stays 0012); a value that is not at most 64 printable characters is an InputError naming the option."""
    from pydantic import ValidationError

    from vvdyno_rt.config import RunConfig
    from vvdyno_rt.errors import InputError

    given = {k: getattr(args, k) for k in _IDENTITY_OPTIONS if getattr(args, k, None) is not None}
    if not given:
        return cfg
    try:
        rc = RunConfig.model_validate({**cfg.run.model_dump(), **given})
    except ValidationError as e:
        field = str(e.errors()[0]["loc"][0])
        raise InputError(f"{_IDENTITY_OPTIONS.get(field, field)} {given.get(field)!r}: expected at most 64 printable "
                         "characters (no control characters)") from None
    return cfg.model_copy(update={"run": rc})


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
