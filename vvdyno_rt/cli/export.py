"""Export a run database's samples: CSV (header = the column names, which carry their units; the meta as a
sidecar <file>.meta.json) or ASAM MDF 4 through asammdf (pip install 'vvdyno-rt[mf4]'): master channel t_s,
one channel per samples column with its unit, the meta embedded as an attachment. --units engineering converts
to rpm, bar and km/h (engineering-us: psi, mph), the unit in each column's name."""

from __future__ import annotations

import sys

from vvdyno_rt.cli.common import check_readable_file, check_writable_path, print_json

HELP = "export a run database to CSV or MF4"


def add_arguments(p) -> None:
    p.add_argument("db", metavar="RUN.sqlite", help="run database")
    p.add_argument("--to", choices=["csv", "mf4"], required=True, help="output format")
    p.add_argument("--units", choices=["si", "engineering", "engineering-us"], default="si",
                   help="si: as stored (rad/s, Pa, m/s); engineering: rpm, bar, km/h; engineering-us: rpm, psi, mph "
                        "(N*m, s and U stay); converted columns are renamed for their unit (w_rpm, dp_bar)")
    p.add_argument("--out", metavar="PATH", help="output file (default: next to the database, .csv / .mf4)")
    p.add_argument("--json", action="store_true", help="print exactly one JSON object on stdout")


def run(args) -> int:
    from vvdyno_rt.reports import export

    check_readable_file(args.db, "RUN.sqlite")
    check_writable_path(args.out or export.default_out(args.db, args.to), "--out" if args.out else "--out (default)")
    try:
        to = export.to_csv if args.to == "csv" else export.to_mf4
        res = to(args.db, args.out, units=args.units)
    except export.ExportError as e:
        print(f"vvdyno-rt export: {e}", file=sys.stderr)
        return 2
    if args.json:
        print_json(res)
    else:
        extra = f", meta {res['meta']}" if "meta" in res else f", {res['channels']} channels on master {res['master']}"
        print(f"export: {res['out']} ({res['rows']} samples, units {res['units']}{extra})")
    return 0
