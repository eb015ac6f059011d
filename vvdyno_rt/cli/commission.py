"""Commission a rig in one sitting, offline on the emulator: identify -> tare -> design -> model check ->
verify inertia | coastdown | response -> a commissioning report in DIR (report.md, commission.json, the fit's and
every procedure's figures, each procedure's run database and report, rig-identified.yaml and the layered
config-commissioned.yaml). Exit 0 only when every step passed, 1 when one failed, 2 bad input."""

from __future__ import annotations

import sys

from vvdyno_rt.cli.common import add_config_options, check_writable_path, load_both, positive_int, print_json, seed_int
from vvdyno_rt.cli.progress import Progress, enabled as progress_enabled

HELP = "identify, tare, design and verify a rig on the emulator; a commissioning report"


def add_arguments(p) -> None:
    add_config_options(p, plant=True)
    p.add_argument("--out", metavar="DIR", required=True, help="the commissioning report's directory")
    p.add_argument("--runs", type=positive_int, default=5, help="verify inertia: runs per rate (default 5, §1066.265)")
    p.add_argument("--seed", type=seed_int, default=1, help="excitation and noise seed (default 1)")
    p.add_argument("--json", action="store_true", help="print exactly one JSON object on stdout")


def run(args) -> int:
    from vvdyno_rt.procedures import commission as com

    cfg, pc = load_both(args)
    check_writable_path(args.out, "--out", kind="dir")
    with Progress(len(com.STEPS), "commission", progress_enabled(args), unit="steps") as bar:
        try:
            res = com.commission(cfg, pc, args.out, inertia_runs=args.runs, seed=args.seed,
                                 progress=(lambda i, name: bar.update(i, name)) if bar.on else None)
        except com.CommissionError as e:
            print(f"vvdyno-rt commission: {e}", file=sys.stderr)
            return 1
    if args.json:
        print_json(res)
    else:
        for s in res["steps"]:
            print(f"  {s['step']:<18} {'PASS' if s['pass'] else 'FAIL'}  {s['criterion']}")
        print(f"commission: {'PASS' if res['pass'] else 'FAIL'}; report {res['report']}")
    return 0 if res["pass"] else 1
