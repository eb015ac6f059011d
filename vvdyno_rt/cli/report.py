"""Report of one run: the paper's figures (speed tracking, dyno vs desired torque, errors, ff/fb effort with
ΔP), drive trace, loop timing (real-time runs) and road fidelity (emulated runs) as PNGs, metrics.json and a
one-page report.md, in DIR (default <db dir>/<stem>-report/). Needs matplotlib (pip install 'vvdyno-rt[report]')."""

from __future__ import annotations

import os
import sys

from vvdyno_rt.cli.common import check_readable_file, check_writable_path, print_json
from vvdyno_rt.cli.progress import Progress, enabled as progress_enabled

HELP = "figures, metrics.json and report.md for a run database"


def add_arguments(p) -> None:
    p.add_argument("db", metavar="RUN.sqlite", help="run database (sim, demo, run, verify)")
    p.add_argument("--out", metavar="DIR", help="output directory (default <db dir>/<stem>-report/)")
    p.add_argument("--json", action="store_true", help="print exactly one JSON object (paths and metrics) on stdout")


def run(args) -> int:
    from vvdyno_rt.reports import report

    check_readable_file(args.db, "RUN.sqlite")
    check_writable_path(args.out or report.default_out(args.db), "--out" if args.out else "--out (default)", kind="dir")
    try:
        with Progress(None, "report", progress_enabled(args), unit="figures") as bar:
            n = [0]

            def saved(name: str) -> None:
                n[0] += 1
                bar.update(n[0], name)

            res = report.make(args.db, args.out, progress=saved if bar.on else None)
    except report.ReportError as e:
        print(f"vvdyno-rt report: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # the disk filled up, ...
        print(f"vvdyno-rt report: --out {args.out or report.default_out(args.db)}: cannot write the report "
              f"({e.strerror or e})", file=sys.stderr)
        return 2
    except (ValueError, TypeError, ArithmeticError, LookupError) as e:
        # samples load_run's checks let through but no figure can be made of: still bad input, not a crash
        # (VVDYNO_TRACEBACK=1 shows where, for a bug report)
        if os.environ.get("VVDYNO_TRACEBACK"):
            raise
        print(f"vvdyno-rt report: {args.db}: cannot make the report from these samples ({type(e).__name__}: {e})",
              file=sys.stderr)
        return 2
    m = res["metrics"]
    if args.json:
        print_json(res)
        return 0
    tr = m.get("trace", {})
    print(f"report: {res['report']}")
    print(f"  figures: {', '.join(res['figures'])}")
    for k, unit in (("speed_track_rms_rpm", "rpm"), ("torque_err_meas_lowpass_std_nm", "N m"), ("road_fidelity_rms_rpm", "rpm"),
                    ("driver_err_std_rpm", "rpm"), ("period_p99_us", "us"), ("compute_p99_us", "us")):
        v = m.get(k)
        if v is not None:
            print(f"  {k:<22} {v:.4g} {unit}")
    if tr.get("available"):
        print(f"  drive trace: {tr['count']} excursion(s) beyond +-{tr['tol_mph']:g} mph within +-{tr['tol_s']:g} s"
              + (f", {tr['time_outside_s']:.1f} s outside, worst {tr['max_beyond_mph']:.2f} mph beyond" if tr["count"] else ""))
        for e in tr["excursions"][:10]:
            print(f"    {e['start_s']:8.2f} - {e['end_s']:8.2f} s  +{e['max_beyond_mph']:.2f} mph")
        if len(tr["excursions"]) > 10:
            print(f"    ... {len(tr['excursions']) - 10} more in metrics.json")
    else:
        print(f"  drive trace: n/a ({tr.get('reason', 'no cycle')})")
    for n in m.get("notes", []):
        print(f"  note: {n}")
    return 0
