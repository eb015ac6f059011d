"""Export a run database's samples: CSV (header = the column names, which carry their units; the meta as a
sidecar <file>.meta.json) or ASAM MDF 4 through asammdf (pip install 'vvdyno-rt[mf4]'): master channel t_s,
one channel per samples column with its unit, the meta embedded as an attachment."""

from __future__ import annotations

import sys

from .common import check_readable_file, check_writable_path, print_json

HELP = "export a run database to CSV or MF4"


def add_arguments(p) -> None:
    p.add_argument("db", metavar="RUN.sqlite", help="run database")
    p.add_argument("--to", choices=["csv", "mf4"], required=True, help="output format")
    p.add_argument("--out", metavar="PATH", help="output file (default: next to the database, .csv / .mf4)")
    p.add_argument("--json", action="store_true", help="print exactly one JSON object on stdout")


def run(args) -> int:
    from .. import export

    check_readable_file(args.db, "RUN.sqlite")
    check_writable_path(args.out or export.default_out(args.db, args.to), "--out" if args.out else "--out (default)")
    try:
        res = export.to_csv(args.db, args.out) if args.to == "csv" else export.to_mf4(args.db, args.out)
    except export.ExportError as e:
        print(f"vvdyno-rt export: {e}", file=sys.stderr)
        return 2
    if args.json:
        print_json(res)
    else:
        extra = f", meta {res['meta']}" if "meta" in res else f", {res['channels']} channels on master {res['master']}"
        print(f"export: {res['out']} ({res['rows']} samples{extra})")
    return 0
