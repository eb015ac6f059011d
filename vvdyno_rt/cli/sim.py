"""Controller + plant emulator in one process, no bus, as fast as the CPU allows; deterministic for a seed.
Writes a run database and prints the metrics (one JSON object with --json)."""

from __future__ import annotations

import sys

from vvdyno_rt.offline import sim
from vvdyno_rt.cycles import load_cycle
from vvdyno_rt.cli.common import (add_config_options, check_writable_path, load_both, new_db_ok, positive_float, print_json,
                     print_table, seed_int)
from vvdyno_rt.cli.progress import Progress, enabled as progress_enabled

HELP = "offline closed-loop simulation (controller + emulator, no bus)"

KEYS = ["speed_track_rms_rpm", "speed_track_max_rpm", "torque_err_true_fullband_std_nm", "torque_err_true_below_10hz_std_nm",
        "torque_err_true_above_10hz_std_nm", "torque_err_true_bands_nm", "torque_err_true_mean_nm", "dyno_torque_noise_nm",
        "torque_err_meas_lowpass_std_nm", "torque_err_true_lowpass_std_nm",
        "torque_err_true_at", "road_fidelity_rms_rpm", "driver_err_std_rpm", "u_saturated_fraction",
        "cell_oscillation_max_nm", "resonance_fallback_at_s", "realtime_factor", "steps", "db"]


def add_arguments(p) -> None:
    add_config_options(p, plant=True)
    p.add_argument("--cycle", help="udds, hwfet, us06, wltc3 or a CSV path (default: the plant config's)")
    p.add_argument("--duration", type=positive_float, metavar="S", help="seconds to run (default: the whole cycle)")
    p.add_argument("--seed", type=seed_int, help="noise seed (default: the plant config's)")
    p.add_argument("--db", metavar="PATH", help="run database (default runs/sim-<utc>.sqlite)")
    p.add_argument("--no-db", action="store_true", help="do not write a run database")
    p.add_argument("--json", action="store_true", help="print exactly one JSON object on stdout")


def run(args) -> int:
    cfg, pc = load_both(args)
    if args.db and not args.no_db:
        check_writable_path(args.db, "--db")
    if args.seed is not None:
        pc.seed = args.seed
    d = pc.driver
    cycle = load_cycle(args.cycle or d.cycle, d.speed_scale, d.min_speed_mps)
    if args.duration is not None and not args.duration > 0:
        print("vvdyno-rt sim: --duration must be > 0", file=sys.stderr)
        return 2
    db = None if args.no_db else (args.db or sim.default_db_path("sim"))
    if db and not new_db_ok(db, "sim"):
        return 2
    if db and not args.db:
        check_writable_path(db, "--db (default)")
    total = cycle.duration_s if args.duration is None else args.duration
    with Progress(total, f"sim {cycle.name}", progress_enabled(args)) as bar:
        res = sim.run(cfg, pc, duration_s=args.duration, cycle=cycle, db_path=db,
                      progress=bar.update if bar.on else None)
    m = res.metrics
    if args.json:
        print_json(m)
    else:
        print(f"sim: {cycle.name} x{d.speed_scale:g} (min {d.min_speed_mps:g} m/s), {m['steps']} steps, structure {cfg.controller.feedback.structure}")
        print_table(m, KEYS)
    return 0
