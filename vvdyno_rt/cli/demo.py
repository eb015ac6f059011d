"""The main job on embedded defaults: the plant emulator and the daemon as two OS processes on the default
bus (vcan0 when it exists, else a python-can-remote hub on 127.0.0.1), in real time; both stopped cleanly
(SIGTERM); prints the tracking metrics (the keys of `sim --json`) plus loop timing, and writes the run
database (the emulator's truth merged into it)."""

from __future__ import annotations

import json
import shutil
import signal
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from vvdyno_rt.reports import metrics as M
from vvdyno_rt.config import load_config

from vvdyno_rt.reports.fidelity import road_fidelity

from vvdyno_rt.runtime.procs import ProcessPair
from vvdyno_rt.flags import State
from vvdyno_rt.telemetry.rundb import merge_truth, read_events, read_meta, read_samples, read_truth, settle, store_plant_truth
from vvdyno_rt.offline.sim import default_db_path
from vvdyno_rt.cli.common import add_config_options, load_both, print_json, print_table, new_db_ok
from vvdyno_rt.cli.common import check_design, check_new_raw_log, check_writable_path, positive_float, rundb_need_bytes
from vvdyno_rt.cli.common_bus import vcan0_exists
from vvdyno_rt.cli.progress import Progress, enabled as progress_enabled

HELP = "emulator + daemon as two processes on the default bus, in real time (no CAN hardware needed)"

# the loopback hub is a websocket server, not a real-time transport: its delivery jitter reaches ms
HUB_SETS = ["supervisor.stale_ms=50"]


def add_arguments(p) -> None:
    add_config_options(p, plant=True)
    p.add_argument("--duration", type=positive_float, default=30.0, metavar="S", help="seconds of closed loop (default 30)")
    p.add_argument("--cycle", help="udds, hwfet, us06, wltc3 or a CSV path (default: the plant config's)")
    p.add_argument("--interface", help="bus interface (default: socketcan on vcan0 when it exists, else the loopback hub)")
    p.add_argument("--channel")
    p.add_argument("--mode", choices=["realtime", "lockstep"], default="realtime",
                   help="lockstep: the emulator advances one period per DynoCommand and the daemon steps per frame")
    p.add_argument("--db", metavar="PATH", help="run database (default runs/demo-<utc>.sqlite)")
    p.add_argument("--raw-log", metavar="PATH", help="raw CAN log of the daemon (.blf / .asc)")
    p.add_argument("--json", action="store_true", help="print exactly one JSON object on stdout")
    p.add_argument("--keep-truth", action="store_true", help="keep the emulator's truth file next to the run database")


def run(args) -> int:
    cfg, pc = load_both(args, codec=True)  # validate everything (the DBC too) before starting anything
    if not args.duration > 0:
        print("vvdyno-rt demo: --duration must be > 0", file=sys.stderr)
        return 2
    check_design(cfg)  # the daemon's design error before either process starts
    db = Path(args.db or default_db_path("demo"))
    if not new_db_ok(db, "demo"):
        return 2
    check_writable_path(db, "--db" if args.db else "--db (default)", need_bytes=rundb_need_bytes(cfg.loop.rate_hz, args.duration))
    if args.raw_log:
        check_new_raw_log(args.raw_log)
    if args.keep_truth:
        check_writable_path(db.with_suffix(".truth.sqlite"), "--keep-truth (next to --db)")
    db.parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="vvdyno-demo-"))
    truth = db.with_suffix(".truth.sqlite") if args.keep_truth else work / "truth.sqlite"
    hub = None
    iface, chan = args.interface, args.channel
    extra_sets: list[str] = []
    if iface is None:
        if vcan0_exists():
            iface, chan = "socketcan", "vcan0"
        else:
            from vvdyno_rt.bus.hub import CanHub

            hub = CanHub("vvdyno-demo", log_path=work / "hub.log", rt_priority=60)
            chan = hub.start()
            iface = "remote"
    if iface == "remote":
        extra_sets += HUB_SETS
    if args.mode == "lockstep":
        extra_sets += ["supervisor.stale_ms=500", "can.rate_check_factor=null", "loop.trigger=frame"]
    # the transport's settings first, the user's --set after them (later wins)
    common = [a for c in args.config for a in ("-c", c)] + [a for s in extra_sets for a in ("--set", s)]
    common += [a for s in args.sets for a in ("--set", s)]
    bus = ["--interface", iface, "--channel", chan]
    plant_opts = [a for f in getattr(args, "plant", []) for a in ("--plant", f)]
    cyc = ["--cycle", args.cycle] if args.cycle else []
    t_start = time.time()
    from vvdyno_rt.runtime.monitor import publish_bus, unpublish_bus

    published = publish_bus(iface, chan, str(db), args.duration)  # `vvdyno-rt monitor` finds this bus
    print(f"demo: bus {iface}:{chan}, {args.duration:g} s; watch it with `vvdyno-rt monitor`"
          + ("" if published else f" --interface {iface} --channel {chan}"), file=sys.stderr, flush=True)
    stop_sig: list[str] = []  # SIGINT / SIGTERM to the demo: both processes stopped cleanly, then the verdict
    old_handlers = {sg: signal.signal(sg, lambda n, _f: stop_sig.append(signal.Signals(n).name))
                    for sg in (signal.SIGINT, signal.SIGTERM)}
    run_argv = ["run", *common, *bus, "--autostart", "--db", str(db), "--json", "--duration", str(args.duration)]
    if args.raw_log:
        run_argv += ["--raw-log", args.raw_log]
    pair = ProcessPair(work, ["emulate", *common, *plant_opts, *bus, *cyc, "--mode", args.mode, "--truth", str(truth),
                              "--json"], run_argv, daemon_after_s=0.5)
    rc = 1
    t_sig = None
    try:
        pair.start()
        # the daemon runs its loop for the duration and stops by itself (same path as SIGTERM); then the
        # emulator gets SIGTERM. A daemon that does not finish in time is stopped with SIGTERM.
        t_run = time.monotonic()
        with Progress(args.duration, "demo", progress_enabled(args)) as bar:
            pair.wait(args.duration + 60.0, stop_when=lambda: bool(stop_sig),
                      every=lambda: bar.update(time.monotonic() - t_run, f"{iface}:{chan}"))
        if stop_sig:
            t_sig = time.monotonic() - t_run
        pair.stop("daemon", daemon_timeout_s=20.0, emulator_timeout_s=10.0)
        d_rc, d_out, e_rc, e_out = pair.daemon_rc, pair.daemon_out, pair.emulator_rc, pair.emulator_out
        if d_rc not in (0, 3) or e_rc != 0:  # 3: the run ended with a latched fault (reported below)
            tail = pair.log_tail("daemon", 3000) + pair.log_tail("emulator", 2000)
            print(f"vvdyno-rt demo: daemon exit {d_rc}, emulator exit {e_rc}\n{tail}", file=sys.stderr)
            return 1
        summary = json.loads(d_out.strip().splitlines()[-1])
        emu_summary = json.loads(e_out.strip().splitlines()[-1])
        meta = read_meta(db)
        merged = merge_truth(db, truth, int(meta["t0_monotonic_ns"]))


        truth_rows = read_truth(truth)
        store_plant_truth(db, truth_rows, float(cfg.loop.dt_s))  # the emulator steps at the loop's period
        from vvdyno_rt.telemetry.rundb import RunDB

        drv = pc.driver
        cycle_label = f"{Path(args.cycle or drv.cycle).stem.upper()} × {drv.speed_scale:g} (min {drv.min_speed_mps:g} m/s)"
        with RunDB(db, new=False) as rdb:  # the cycle as driven, for `report` (the daemon does not know it)
            rdb.set_meta("cycle", cycle_label)
        rc = 0 if summary.get("fault", "NONE") == "NONE" else 3
    finally:
        for p in (pair.daemon, pair.emulator):
            if p is not None and p.poll() is None:
                p.kill()
        if hub is not None:
            hub.stop()
        unpublish_bus(published)
        for sg, h in old_handlers.items():
            signal.signal(sg, h)
        shutil.rmtree(work, ignore_errors=True)  # its logs, the truth (unless --keep-truth), the relay's log
    # metrics over the RUNNING part, same keys as sim --json
    run_cfg = load_config(args.config, extra_sets + [s for s in args.sets if not s.startswith("plant.")])
    s = read_samples(db)
    running = s["state"] == int(State.RUNNING)
    dt = run_cfg.loop.dt_s
    sr = {k: v[running] for k, v in s.items()}
    truth_ok = {k: sr[k] for k in ("w_true_rad_s", "t_veh_true_nm", "t_dyno_true_nm", "v_cycle_mps")}
    if not all(np.all(np.isfinite(v)) for v in truth_ok.values()):
        for k in truth_ok:
            sr[k] = np.where(np.isfinite(sr[k]), sr[k], np.nan)
    m = (M.compute(run_cfg, sr, dt, j_shaft_true=pc.shaft.j_shaft_kgm2) if running.sum() > 100
         else {"steps": int(running.sum())})
    ticks = int(summary.get("ticks", 0))
    wall = time.time() - t_start
    t_run_s = sr["t_s"]
    win = (float(t_run_s[0]), float(t_run_s[-1])) if len(t_run_s) else (None, None)
    rticks = sr["tick"].astype(np.int64)
    # road fidelity on the plant's clock (vvdyno_rt/reports/fidelity.py): the same number `report` computes
    if win[0] is not None:
        t0n = int(meta["t0_monotonic_ns"])
        rf = road_fidelity(run_cfg, truth_rows, float(cfg.loop.dt_s), t0n + win[0] * 1e9, t0n + win[1] * 1e9)
        m["road_fidelity_rms_rpm"], m["road_fidelity_max_rpm"] = rf["road_fidelity_rms_rpm"], rf["road_fidelity_max_rpm"]
        m["road_fidelity_clock"] = "plant"
        m["plant_steps_in_window"] = rf["plant_steps"]
    m.update({
        "realtime_factor": 1.0,
        "steps": int(len(s["t_s"])),
        "running_steps": int(running.sum()),
        "window": (f"RUNNING t = {win[0]:.3f} .. {win[1]:.3f} s ({int(running.sum())} ticks)" if win[0] is not None
                   else "no RUNNING ticks"),
        "window_start_s": win[0],
        "window_end_s": win[1],
        "db": str(db),
        "cycle": cycle_label,
        "bus": f"{iface}:{chan}",
        "mode": args.mode,
        "period_jitter_p50_us": summary.get("period_jitter_p50_us"),
        "period_jitter_p99_us": summary.get("period_jitter_p99_us"),
        "period_jitter_p999_us": summary.get("period_jitter_p999_us"),
        "overruns": summary.get("overruns"),
        "overrun_fraction": (summary.get("overruns", 0) / ticks) if ticks else None,
        "compute_p99_us": summary.get("compute_p99_us"),
        "frames_missed": int(summary["rx"].get("lost_frames", 0)) + int(summary["rx"].get("rejected", 0)),
        "ticks_without_new_cell": summary.get("ticks_without_cell"),
        "missing_ticks": int(s["tick"][-1] + 1 - len(s["tick"])) if len(s["tick"]) else None,
        # ticks the schedule skipped (overruns) between the window's first and last RUNNING tick: no row, no command
        "missing_ticks_in_window": (int(rticks[-1] - rticks[0] + 1) - int(((s["tick"] >= rticks[0]) & (s["tick"] <= rticks[-1])).sum()))
        if len(rticks) else None,
        "final_state": summary.get("final_state"),
        "fault": summary.get("fault"),
        "truth_rows_merged": merged,
        "emulator_timeout_steps": emu_summary.get("timeout_steps"),
        "wall_s": wall,
    })
    faults = [e for e in read_events(db) if e[2] == "fault"]
    if faults:
        m["fault_t_s"] = round(faults[0][0], 3)
        m["fault_detail"] = faults[0][3]
    # the verdict, last: completed, the fault that ended the RUNNING part (the metrics cover only that part), or
    # the signal that stopped the demo
    if rc == 3 and faults:
        f = faults[0]
        verdict = (f"FAULT {f[3].get('fault')} (code {f[3].get('code')}) at t = {f[0]:.3f} s of {args.duration:g}; "
                   f"the metrics cover the {m['running_steps']} RUNNING ticks before it")
    elif rc == 3:
        verdict = f"FAULT {summary.get('fault')} (its time was not recorded)"
    elif stop_sig:
        verdict = f"stopped by {stop_sig[0]} at t = {t_sig:.1f} s of {args.duration:g}"
        rc = 130 if stop_sig[0] == "SIGINT" else 143
    else:
        verdict = f"completed {args.duration:g} s without a fault"
    m["verdict"] = verdict
    settle(db)  # one file: no -wal/-shm beside the closed run database
    if args.json:
        print_json(m)
    else:
        print(f"demo: {m['bus']} {args.mode}, {m['steps']} ticks ({m['running_steps']} RUNNING), db {db}")
        print(f"  window                  {m['window']}")
        print_table(m, ["speed_track_rms_rpm", "speed_track_max_rpm", "torque_err_true_fullband_std_nm",
                        "torque_err_true_bands_nm", "torque_err_true_mean_nm", "dyno_torque_noise_nm",
                        "torque_err_meas_lowpass_std_nm", "torque_err_true_lowpass_std_nm", "torque_err_true_at",
                        "road_fidelity_rms_rpm", "road_fidelity_max_rpm", "driver_err_std_rpm", "u_saturated_fraction",
                        "cell_oscillation_max_nm", "resonance_fallback_at_s",
                        "period_jitter_p50_us", "period_jitter_p99_us", "period_jitter_p999_us",
                        "overruns", "overrun_fraction", "missing_ticks_in_window", "compute_p99_us", "frames_missed", "fault"])
    print(f"demo: {verdict}", file=sys.stderr if args.json else sys.stdout)
    return rc
