"""The plant emulator as its own process on the bus: torque cell + dyno drive + the vehicle under test.
SIGUSR1 toggles a silent torque cell, SIGUSR2 the drive's emergency stop (fault injection for tests and drills).
Publishes TorqueCell at the loop rate and DynoStatus every 10 periods; applies DynoCommand with the drive's
own timeout (no command for command_timeout_ms -> U = 0)."""

from __future__ import annotations

import json
import signal
import sys

from vvdyno_rt.bus.factory import close_bus
from vvdyno_rt.plant.emulator import Emulator, default_cycle
from vvdyno_rt.cli.common import (add_config_options, check_writable_path, load_both, nonneg_float, positive_float, print_json,
                     rt_priority, seed_int)
from vvdyno_rt.cli.common_bus import add_bus_options, bus_overrides, open_codec_and_bus

HELP = "run the plant emulator on the CAN bus (stands in for the dyno hardware)"


def add_arguments(p) -> None:
    add_config_options(p, plant=True)
    add_bus_options(p)
    p.add_argument("--mode", choices=["realtime", "lockstep"], default="realtime")
    p.add_argument("--cycle", help="udds, hwfet, us06, wltc3 or a CSV path")
    p.add_argument("--duration", type=positive_float, metavar="S")
    p.add_argument("--profile", metavar="JSON",
                   help='the vehicle torque as a verification profile instead of the driver, e.g. '
                        '\'{"kind": "step", "level": 16.7, "step": 25, "t_on": 2, "t_off": 4}\' (verify over the bus)')
    p.add_argument("--initial-speed", type=nonneg_float, metavar="M_S", help="start at this vehicle speed (a constant cycle)")
    p.add_argument("--hold", action="store_true",
                   help="hold the plant (publishing) until the first enabled DynoCommand; time 0 is then")
    p.add_argument("--seed", type=seed_int)
    p.add_argument("--truth", metavar="PATH", help="write the emulator's truth (SQLite) here")
    p.add_argument("--truth-dir", metavar="DIR", help="a new truth file DIR/truth-<utc>.sqlite for each start (the bench unit)")
    p.add_argument("--lockstep-timeout", type=positive_float, default=0.05, metavar="S",
                   help="lockstep: advance at U = 0 when no DynoCommand arrives within S")
    p.add_argument("--rt-priority", type=rt_priority, default=70, metavar="N",
                   help="best-effort SCHED_FIFO priority for the emulator (below the daemon's); 0 = none")
    p.add_argument("--json", action="store_true")


def run(args) -> int:
    args.sets = list(args.sets) + bus_overrides(args)
    cfg, pc = load_both(args, codec=True)
    if args.seed is not None:
        pc.seed = args.seed
    profile = None
    try:
        if args.profile is not None:
            from vvdyno_rt.procedures.runner import Profile

            profile = Profile.from_json(args.profile)
        if args.hold and args.mode != "realtime":
            raise ValueError("--hold is for --mode realtime (lockstep already waits for each command)")
        if args.initial_speed is not None and not args.initial_speed >= 0.0:
            raise ValueError(f"--initial-speed must be >= 0 m/s, got {args.initial_speed}")
    except (ValueError, TypeError) as e:
        print(f"vvdyno-rt emulate: --profile / --initial-speed: {e}", file=sys.stderr)
        return 2
    if args.initial_speed is not None:
        from vvdyno_rt.procedures.runner import const_cycle

        cycle = const_cycle(args.initial_speed, max(args.duration or 0.0, 1.0) + 3600.0)
    else:
        cycle = default_cycle(pc, args.cycle)
    if args.truth and args.truth_dir:
        print("vvdyno-rt emulate: --truth and --truth-dir: give one", file=sys.stderr)
        return 2
    if args.truth:
        check_writable_path(args.truth, "--truth")
    if args.truth_dir:
        check_writable_path(args.truth_dir, "--truth-dir", kind="dir")
    if args.truth_dir:
        from vvdyno_rt.offline.sim import default_db_path

        args.truth = str(default_db_path("truth", args.truth_dir))
    codec, bus = open_codec_and_bus(cfg, "emulate")
    if bus is None:
        return 1
    emu = Emulator(cfg, pc, bus, codec, mode=args.mode, cycle=cycle, truth_path=args.truth,
                   lockstep_timeout_s=args.lockstep_timeout, t_veh_profile=profile, hold=args.hold)
    rt = None
    if args.rt_priority > 0:
        from vvdyno_rt.runtime import rtsetup

        rt = rtsetup.apply(priority=args.rt_priority, cpus=None, lock_memory=False, dma_latency=False, gc_freeze=True)
    signal.signal(signal.SIGTERM, emu.request_stop)
    signal.signal(signal.SIGINT, emu.request_stop)
    signal.signal(signal.SIGUSR1, emu.toggle_mute)  # fault injection: torque cell silent / back
    signal.signal(signal.SIGUSR2, emu.toggle_estop)  # fault injection: the drive's E-stop pressed / released
    print(json.dumps({"event": "emulator_started", "mode": args.mode, "cycle": cycle.name, "truth": args.truth}),
          file=sys.stderr, flush=True)
    try:
        summary = emu.run(args.duration)
    finally:
        close_bus(bus)
        if rt is not None:
            rt.close()
    if args.json:
        print_json(summary)
    return 0
