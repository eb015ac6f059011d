"""Dynamometer verification after 40 CFR part 1066 subpart C, on the offline closed loop (controller + emulator
in one process), or with --interface/--channel through the daemon and the emulator as two processes on that bus
in real time (--interface remote without --channel: a loopback hub):

  inertia    §1066.265  constant vehicle torque, 10->40 and 40->10 mph at 1, 2, ... mph/s (up to what the dyno
                        can hold), five runs each; mean emulated acceleration vs F/M_eff (±1.0 %, goal ±0.25 %)
  coastdown  §1066.270  coast from ~80 mph (or the overspeed limit) to 10 mph; force per 10 mph band vs
                        A + B v + C v^2 (±max(9 N, 1 %), goal ±1 %)
  response   §1066.245  steps in vehicle torque from cruise; settling time of the dyno torque into ±10 % of
                        the step around its final value (< 100 ms, goal < 50 ms) and its steady-state error, at
                        0.5 mph/s and the highest rate the swashplate can step within 80 ms (each result shows
                        that physical slew floor)

Each result is printed next to its tolerance. Exit 0 pass, 1 fail, 2 bad input. The runs are recorded in one
run database (meta mode verify-<kind>, verify_json = the full result)."""

from __future__ import annotations

import contextlib
import math
import shutil
import sys

from vvdyno_rt.offline import sim

from vvdyno_rt.procedures import verify
from vvdyno_rt.procedures.runner import OFFLINE, Recorder, VerifyError
from vvdyno_rt.units import MPH_MPS
from vvdyno_rt.cli.common import add_config_options, load_both, print_json, new_db_ok
from vvdyno_rt.cli.common import check_writable_path, positive_float, positive_int, seed_int, unit_fraction
from vvdyno_rt.cli.common_bus import ProcessRunner, runner_options_error
from vvdyno_rt.cli.progress import Progress, enabled as progress_enabled

HELP = "verification procedures after 40 CFR 1066 (inertia, coastdown, response) on the emulator"


def add_arguments(p) -> None:
    p.add_argument("kind", choices=sorted(verify.KINDS), help="which procedure")
    add_config_options(p, plant=True)
    p.add_argument("--rates", metavar="LIST", help="mph/s, comma separated (inertia: both directions unless "
                   "--decel-rates; response: the step sizes). Default: 1, 2, ... up to the envelope (inertia), "
                   "0.5 and the highest rate the swashplate slew allows (response)")
    p.add_argument("--decel-rates", metavar="LIST", help="inertia: deceleration rates, mph/s")
    p.add_argument("--runs", type=positive_int, help="runs per rate (inertia, default 5) or coastdowns (default 1), noise seeds seed..seed+N-1")
    p.add_argument("--seed", type=seed_int, help="first noise seed (default: the plant config's)")
    p.add_argument("--speed", type=positive_float, metavar="MPH", help="coastdown: top of the bands (default 80); response: cruise speed (default 30)")
    p.add_argument("--margin", type=unit_fraction, default=verify.DEFAULT_MARGIN,
                   help="share of the rig's nominal K x |U limit| the rate envelope may use (default %(default)s)")
    p.add_argument("--powertrain-limit", type=positive_float, metavar="NM",
                   help="inertia: the vehicle's torque limit for the test (default: enough for every planned rate)")
    p.add_argument("--interface", help="run each segment through the daemon and the emulator as processes on this "
                   "bus, in real time (socketcan, remote, ...)")
    p.add_argument("--channel", help="the bus channel (vcan0, ...; remote without it: a loopback hub)")
    p.add_argument("--db", metavar="PATH", help="run database (default runs/verify-<kind>-<utc>.sqlite)")
    p.add_argument("--no-db", action="store_true", help="do not write a run database")
    p.add_argument("--json", action="store_true", help="print exactly one JSON object (the full result) on stdout")


def _rates(text: str | None, what: str) -> list[float] | None:
    if text is None:
        return None
    try:
        out = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise ValueError(f"{what}: expected comma-separated numbers (mph/s), got {text!r}") from None
    if not out or any(not (math.isfinite(x) and x > 0) for x in out):
        raise ValueError(f"{what}: rates must be positive mph/s, got {text!r}")
    return out


def run(args) -> int:
    me = f"vvdyno-rt verify {args.kind}"
    why = runner_options_error(args)
    if why:
        print(f"{me}: {why}", file=sys.stderr)
        return 2
    cfg, pc = load_both(args, codec=bool(getattr(args, "interface", None)))  # ConfigError -> exit 2
    try:
        rates = _rates(args.rates, "--rates")
        decel = _rates(args.decel_rates, "--decel-rates")
        if args.runs is not None and args.runs < 1:
            raise ValueError("--runs must be >= 1")
        if not (0 < args.margin <= 1):
            raise ValueError("--margin must be in (0, 1]")
        if args.powertrain_limit is not None and not args.powertrain_limit > 0:
            raise ValueError("--powertrain-limit must be > 0")
        if args.speed is not None and not args.speed > 0:
            raise ValueError("--speed must be > 0")
        if args.kind != "inertia" and (decel is not None or args.powertrain_limit is not None):
            raise ValueError("--decel-rates and --powertrain-limit are for inertia only")
        if args.kind == "coastdown" and rates is not None:
            raise ValueError("--rates is for inertia and response")
    except ValueError as e:
        print(f"{me}: {e}", file=sys.stderr)
        return 2
    db = None if args.no_db else str(args.db or sim.default_db_path(f"verify-{args.kind}"))
    if db and not new_db_ok(db, f"verify {args.kind}"):
        return 2
    if db:
        check_writable_path(db, "--db" if args.db else "--db (default)")
    rec = Recorder(db, args.kind, cfg, pc)
    seed = args.seed
    runner = OFFLINE
    stack = contextlib.ExitStack()
    try:
        # with --interface each segment through the daemon and the emulator as processes on that bus
        runner = stack.enter_context(ProcessRunner(args, "vvdyno-verify")) or OFFLINE
        bar = stack.enter_context(Progress(None, f"verify {args.kind}", progress_enabled(args), unit="segments"))
        if bar.on:
            runner = _Counted(runner, bar)
        if args.kind == "inertia":
            res = verify.inertia(cfg, pc, rates=rates, decel_rates=decel, runs=args.runs or 5, seed0=seed,
                                 margin=args.margin, powertrain_limit_nm=args.powertrain_limit, recorder=rec,
                                 runner=runner)
        elif args.kind == "coastdown":
            res = verify.coastdown(cfg, pc, v_top_mph=args.speed or 80.0, runs=args.runs or 1, seed0=seed,
                                   recorder=rec, runner=runner)
        else:
            res = verify.response(cfg, pc, rates=rates, v0_mph=args.speed or 30.0, seed=seed, margin=args.margin,
                                  recorder=rec, runner=runner)
    except VerifyError as e:
        rec.finish({"pass": False, "error": str(e)})
        print(f"{me}: {e}", file=sys.stderr)
        return 2 if getattr(runner, "inner", runner) is OFFLINE else 1
    finally:
        stack.close()
    runner = getattr(runner, "inner", runner)
    res["runner"] = runner.name
    if runner is not OFFLINE:
        res["bus"] = f"{runner.interface}:{runner.channel}"
        res["bus_segments"] = runner.segments
        # the segments' samples are in the verify run database; the per-segment files (configs, the daemon's
        # run database, the emulator's truth, logs) are kept only when a segment failed (VerifyError above)
        shutil.rmtree(runner.work, ignore_errors=True)
    res["db"] = db
    rec.finish(res)
    if args.json:
        print_json(res)
    else:
        print_text(res)
    return 0 if res["pass"] else 1


def _verdict(x: dict) -> str:
    return ("PASS" if x["pass"] else "FAIL") + (", goal met" if x.get("goal_met") else ", goal missed")


def print_text(res: dict, out=None) -> None:
    out = out or sys.stdout
    kind = res["kind"]
    w = lambda s="": print(s, file=out)  # noqa: E731
    w(f"verify {kind}: {res['procedure']}, vehicle {res['vehicle']}"
      + (f", over the bus {res['bus']} (daemon + emulator processes, real time)" if res.get("bus") else ""))
    if kind == "inertia":
        env = res["envelope"]
        w(f"  M_eff {res['effective_mass_kg']:.0f} kg, J_veh {env['j_veh_kgm2']:.2f} kg m^2, J_shaft/J_veh "
          f"{100 * env['j_shaft_over_j_veh']:.2f} %; envelope over {env['window_mph'][0]:g}-{env['window_mph'][1]:g} mph "
          f"({100 * env['margin']:.0f} % of {env['k_nm_per_u']:.1f} N m/U): accel <= {env['max_accel_mph_s']:.2f} mph/s, "
          f"decel <= {env['max_decel_mph_s']:.2f} mph/s; powertrain limit {res['powertrain_limit_nm']:.0f} N m, "
          f"{res['runs_per_rate']} runs per rate")
        for x in res["results"]:
            errs = ", ".join(f"{r['error_pct']:+.3f}" for r in x["runs"])
            w(f"  {x['direction']} {x['rate_mph_s']:g} mph/s ({x['window_mph'][0]:g}->{x['window_mph'][1]:g} mph, "
              f"T_veh {x['t_veh_nm']:.1f} N m): error mean {x['mean_error_pct']:+.3f} %, worst {x['max_abs_error_pct']:.3f} %"
              f"  [tolerance +-{x['tolerance_pct']:g} %, goal +-{x['goal_pct']:g} %]  {_verdict(x)}   runs: {errs}")
    elif kind == "coastdown":
        rl = res["road_load_si"]
        w(f"  M_eff {res['effective_mass_kg']:.0f} kg, target F = {rl['a_n']:.1f} + {rl['b_n_per_mps']:.3f} v + "
          f"{rl['c_n_per_mps2']:.4f} v^2 N (v in m/s), coasting from {res['start_mph']:g} mph, {res['runs']} run(s)")
        for x in res["results"]:
            hi, lo = x["band_mph"]
            w(f"  {hi:g}-{lo:g} mph: F {x['f_meas_n']:.1f} N vs target {x['f_target_n']:.1f} N: error {x['error_n']:+.2f} N "
              f"({x['error_pct']:+.3f} %)  [tolerance +-{x['tolerance_n']:.1f} N, goal +-{x['goal_pct']:g} %]  {_verdict(x)}")
    else:
        w(f"  J_veh {res['j_veh_kgm2']:.2f} kg m^2, cruise {res['speed_mph']:g} mph (T_veh {res['t_veh_base_nm']:.1f} N m), "
          f"powertrain lag {res['powertrain_time_constant_s']:g} s (a step at the shaft)")
        w(f"  the swashplate can step up to {res['slew_limited_max_rate_mph_s']:g} mph/s within 100 ms (the dyno holds "
          f"{res['envelope']['max_accel_mph_s']:.2f} mph/s steady); slew floor = that physical limit for each step")
        for x in res["results"]:
            w(f"  {x['rate_mph_s']:g} mph/s {x['edge']:4s} (T_veh {x['t_veh_step_nm']:+.1f} N m, T_dyno {x['t_dyno_step_nm']:+.1f} N m): "
              f"settling {1e3 * x['settling_s']:.0f} ms (within +-10 % of the step around its final value: the one counted; "
              f"slew floor {1e3 * x['slew_floor_s']:.0f} ms) "
              f"[tolerance < {1e3 * x['tolerance_s']:.0f} ms, goal < "
              f"{1e3 * x['goal_s']:.0f} ms]  {_verdict(x)}; steady-state error {x['steady_state_error_nm']:+.2f} N m "
              f"({x['steady_state_error_pct_of_step']:+.2f} % of the step); rise 10-90 % {1e3 * x['rise_10_90_s']:.0f} ms, "
              f"overshoot {x['overshoot_pct']:.0f} %; not counted: +-10 % of the final value itself (a literal reading of "
              f"§1066.245) {1e3 * x['settling_cfr_s']:.0f} ms")
    for n in res.get("notes", []):
        w(f"  note: {n}")
    w(f"result: {'PASS' if res['pass'] else 'FAIL'} ({'goal met' if res['goal_met'] else 'goal missed'})"
      + (f"; db {res['db']}" if res.get("db") else ""))


class _Counted:
    """The procedure's runner, counting its segments on the progress bar (a terminal only)."""

    def __init__(self, inner, bar) -> None:  # noqa: ANN001
        self.inner, self.bar, self.n = inner, bar, 0
        self.name = inner.name

    def segment(self, cfg, pc, v0_mps, duration_s, profile, mode):  # noqa: ANN001, ANN201
        self.bar.update(self.n, f"{mode}: {duration_s:.0f} s from {v0_mps / MPH_MPS:.0f} mph")
        out = self.inner.segment(cfg, pc, v0_mps, duration_s, profile, mode)
        self.n += 1
        self.bar.update(self.n, mode)
        return out
