"""Identify the rig's physical model on the emulator (commissioning): an excitation of U (a PRBS on a weak speed
loop over a staircase of set speeds, inside the speed band and below the supervisor's overspeed) runs through the
supervised tick, first with the vehicle side passive (T_veh = 0), then with the vehicle applying torque steps (the
torque cell's reading is what separates K from the inertia: with T_veh = 0 alone only K/J, a, b/J and J_trans are
identifiable). A least-squares fit of the model of docs/physics.md#sign-conventions -- K pumping and motoring, the swashplate pole a, the
damping b, J_dyno and J_trans -- is printed with 95 % intervals (from the Jacobian, inflated by the residuals'
autocorrelation; model error is not in them) and the fit residuals, with the controller's eq.-12-form model
(k, p1, p2) derived from it. --out writes a YAML fragment to layer on the rig config (-c rig.yaml -c FRAGMENT).
With --interface/--channel each segment runs through the daemon (`vvdyno-rt run --excitation PLAN --segment N`, the
Excitation in the controller's place under the daemon's own supervisor) and the emulator as two processes on that
bus, in real time, as `verify --interface` does (remote without --channel: a loopback hub); the fit takes what the
daemon measured and commanded.
Exit 0 done, 1 the supervisor faulted during the excitation (safe stop) or the fit did not converge, 2 bad input."""

from __future__ import annotations

import math
import sys

from vvdyno_rt.procedures import identify as ident
from vvdyno_rt.cli.common import add_config_options, check_writable_path, load_both, nonneg_float, nonneg_int, positive_float
from vvdyno_rt.cli.common import print_json, seed_int
from vvdyno_rt.cli.common_bus import ProcessRunner, runner_options_error

_OPTION = {"max_rpm": "--max-rpm", "amplitude_u": "--amplitude", "passive_s": "--passive-s", "vehicle_s": "--vehicle-s",
           "vehicle_torque_nm": "--vehicle-torque"}

HELP = "identify the rig's K (per quadrant), a, b, J on the emulator; derive the controller's model"


def add_arguments(p) -> None:
    add_config_options(p, plant=True)
    p.add_argument("--out", metavar="FRAGMENT.yaml", help="write the identified rig.* and controller.feedback.model "
                   "as a config fragment (layer it: -c rig.yaml -c FRAGMENT.yaml)")
    p.add_argument("--max-rpm", type=positive_float, default=2000.0,
                   help="top set speed (default 2000; never above 0.75 x supervisor.overspeed_rpm)")
    p.add_argument("--amplitude", type=positive_float, default=0.15, metavar="U",
                   help="PRBS amplitude in U (default 0.15)")
    p.add_argument("--passive-s", type=positive_float, default=30.0, metavar="S", help="passive segment (default 30 s)")
    p.add_argument("--vehicle-s", type=positive_float, default=30.0, metavar="S",
                   help="vehicle-torque segment (default 30 s)")
    p.add_argument("--vehicle-torque", type=nonneg_float, default=20.0, metavar="NM",
                   help="vehicle torque step level (default 20 N m); 0: passive only, J_dyno then taken from "
                        "rig.j_dyno_kgm2 (K and J are not separable with T_veh = 0)")
    p.add_argument("--delay", type=nonneg_int, metavar="N", help="the cell's delay in samples (default: fitted, 0..3)")
    p.add_argument("--seed", type=seed_int, default=1, help="excitation seed (default 1)")
    p.add_argument("--interface", help="run each segment through the daemon (run --excitation) and the emulator as "
                   "processes on this bus, in real time (socketcan, remote, ...), as verify does")
    p.add_argument("--channel", help="the bus channel (vcan0, ...; remote without it: a loopback hub)")
    p.add_argument("--runs-dir", metavar="DIR", help="with --interface: keep each segment's run database here "
                   "(run-<N>-<kind>.sqlite), to fit again later with --from-runs")
    p.add_argument("--from-runs", nargs="+", metavar="DB", help="fit these run databases instead of running an "
                   "excitation: recordings of `vvdyno-rt run --excitation PLAN --segment N` (on a rig, or kept by "
                   "--runs-dir); measured signals only, no emulator, no truth")
    p.add_argument("--drive-timeout-ms", type=positive_float, default=10.0, metavar="MS",
                   help="with --from-runs: the drive's own command timeout (a tick the daemon skipped holds the last "
                        "command this long, then U = 0; default 10, the DBC's DynoCommand note)")
    p.add_argument("--json", action="store_true", help="print exactly one JSON object on stdout")


def _from_runs(args, me: str) -> int:
    if args.interface or args.channel:
        print(f"{me}: --from-runs fits recordings: it takes no --interface / --channel", file=sys.stderr)
        return 2
    if args.out:
        check_writable_path(args.out, "--out")
    try:
        res, cfg = ident.from_runs(args.from_runs, command_timeout_ms=args.drive_timeout_ms, delay_samples=args.delay)
    except ident.IdentifyError as e:
        print(f"{me}: {e}", file=sys.stderr)
        return 2
    res["runner"] = "from-runs"
    res["emulator_truth"] = None
    return _report(args, res, cfg)


def run(args) -> int:
    me = "vvdyno-rt identify"
    if args.from_runs:
        return _from_runs(args, me)
    if args.runs_dir and not args.interface:
        print(f"{me}: --runs-dir keeps the segments' run databases of an identify over a bus: it needs --interface",
              file=sys.stderr)
        return 2
    why = runner_options_error(args)
    if why:
        print(f"{me}: {why}", file=sys.stderr)
        return 2
    cfg, pc = load_both(args, codec=bool(args.interface))
    if args.out:
        check_writable_path(args.out, "--out")
    try:
        plan = ident.plan(cfg, max_rpm=args.max_rpm, amplitude_u=args.amplitude, passive_s=args.passive_s,
                          vehicle_s=args.vehicle_s, vehicle_torque_nm=args.vehicle_torque, seed=args.seed)
    except ident.IdentifyError as e:
        opt = _OPTION.get(e.field or "", "")
        print(f"{me}: {opt + ': ' if opt else ''}{e}", file=sys.stderr)
        return 2
    try:
        # with --interface each segment through the daemon and the emulator as processes on that bus
        with ProcessRunner(args, "vvdyno-identify") as runner:
            res = ident.identify(cfg, pc, plan, runner=runner, delay_samples=args.delay)
    except ident.IdentifyError as e:
        print(f"{me}: {e}", file=sys.stderr)
        return 1
    res["runner"] = "offline" if runner is None else "bus"
    if runner is not None:
        res["bus"] = f"{runner.interface}:{runner.channel}"
        res["bus_segments"] = runner.segments
        import shutil

        if args.runs_dir:
            from pathlib import Path

            keep = Path(args.runs_dir)
            keep.mkdir(parents=True, exist_ok=True)
            for n, seg in enumerate(runner.segments):
                dst = keep / f"run-{n:03d}-{plan.segments[n].kind}.sqlite"
                shutil.copyfile(seg["run_db"], dst)
                seg["run_db"] = str(dst)

        # the segments' files (configs, run databases, truth, logs) are kept only when a segment failed (above)
        shutil.rmtree(runner.work, ignore_errors=True)
    res["emulator_truth"] = ident.plant_truth(pc, cfg)
    return _report(args, res, cfg)


def _report(args, res: dict, cfg) -> int:
    """--out, then the result (JSON or text); exit 1 when the fit did not converge or is singular."""
    if args.out:
        write_fragment(args.out, res, cfg)
        res["out"] = args.out
    if args.json:
        print_json(res)
    else:
        print_text(res)
    return 1 if any("did not converge" in n or "singular" in n for n in res["notes"]) else 0


def write_fragment(path: str, res: dict, cfg) -> None:
    import yaml

    p, ci = res["params"], res["ci95"]
    lines = ["# vvdyno-rt identify: the rig's physical model, identified on the emulator; layer on the rig config",
             "# (-c rig.yaml -c this.yaml). 95 % intervals (statistical, from the fit's Jacobian):"]
    for k in ident.PARAMS:
        lines.append(f"#   {k:22s} {p[k]:.6g}" + (f" +- {ci[k]:.3g}" if math.isfinite(ci[k]) else " (fixed)"))
    lines.append(f"#   efficiency from the mean K of the quadrants at rig.dp_nominal_psi {cfg.rig.dp_nominal_psi:g} and "
                 f"rig.displacement_max_cc_per_rev {cfg.rig.displacement_max_cc_per_rev:g};")
    lines.append("#   the adaptive gain (controller.feedforward.adapt_*) learns the pumping / motoring split.")
    for n in res["notes"]:
        lines.append(f"# note: {n}")
    text = "\n".join(lines) + "\n" + yaml.safe_dump(res["fragment"], sort_keys=False)
    with open(path, "w", encoding="utf-8") as f:
        f.write(text)


def print_text(res: dict) -> None:
    p, ci, tr = res["params"], res["ci95"], res.get("emulator_truth") or {}
    pl = res.get("plan")
    if pl is not None:
        print(f"excitation: PRBS +-{pl['amplitude_u']:g} U over set speeds, band {pl['speed_band_rpm'][0]:.0f}-"
              f"{pl['speed_band_rpm'][1]:.0f} rpm (max reached {res['max_speed_rpm']:.0f} rpm); segments "
              + ", ".join(f"{s['kind']} {s['duration_s']:g} s" for s in pl["segments"]))
    for r in res.get("runs", []):
        print(f"from {r['db']}: segment {r['segment']} ({r['kind']}), {r['ticks']} ticks, {r['ticks_held']} held, "
              f"{r['ticks_not_running']} not RUNNING")
    print(f"{'parameter':24s} {'identified':>12s} {'95 % CI':>12s} {'emulator':>12s} {'error':>8s}")
    for k in ident.PARAMS:
        c = f"+-{ci[k]:.3g}" if math.isfinite(ci[k]) else "fixed"
        t = tr.get(k)
        e = f"{100 * (p[k] / t - 1):+.2f} %" if t else ""
        print(f"{k:24s} {p[k]:12.6g} {c:>12s} {t if t is not None else '':>12.6g} {e:>8s}")
    m = res["controller_model"]
    print(f"controller model (eq. 12 form): k {m['k']:.5g}, p1 {m['p1']:.5g}, p2 {m['p2']:.5g} "
          f"(K {m['k_nm_per_u']:.5g} N m/U mean of the quadrants, J_shaft {m['j_shaft_kgm2']:.5g} kg m^2)")
    for name, r in res["residuals"].items():
        extra = f", torque rms {r['torque_rms_nm']:.3f} N m" if "torque_rms_nm" in r else ""
        print(f"residuals {name}: speed rms {r['speed_rms_rpm']:.3f} rpm, max {r['speed_max_rpm']:.3f} rpm{extra}")
    print(f"loop delay (command to measurement) {res['delay_samples']:g} samples; {res['nfev']} evaluations")
    if res.get("bus"):
        segs = res.get("bus_segments") or []
        held = ", ".join(f"{(x.get('identify') or {}).get('ticks_held', 0)}" for x in segs)
        print(f"over the bus {res['bus']} (daemon run --excitation + emulator processes, real time): "
              f"ticks on a held cell sample per segment {held} (left out of the fit)")
    for n in res["notes"]:
        print(f"note: {n}")
    if res.get("out"):
        print(f"wrote {res['out']}")

