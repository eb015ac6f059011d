"""Wake-up lateness of a fixed-rate loop: time.sleep vs clock_nanosleep vs clock_nanosleep + RT setup.

    python bench/bench_clock.py [--cycles 5000] [--period-us 1000] [--variants sleep,cns,cns_slack,cns_rt]

Each variant runs in its own child process (RT setup cannot be undone) and the variants run one
after another, so compare them as ratios within one run (VM host stalls dominate max). Prints JSON:
{variant: {p50_us, p99_us, p999_us, max_us, mean_us, overruns, rt_granted}}.

  sleep      time.sleep(deadline - now) on an absolute monotonic grid (default 50 us timer slack)
  cns        PeriodicSchedule (ctypes clock_nanosleep TIMER_ABSTIME), default timer slack
  cns_slack  same + prctl(PR_SET_TIMERSLACK, 1)
  cns_rt     same + SCHED_FIFO 80, mlockall, affinity (last CPU), gc.freeze/disable, /dev/cpu_dma_latency=0
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from array import array
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

VARIANTS = ("sleep", "cns", "cns_slack", "cns_rt")


def _percentiles(lat_ns: array, overruns: int, extra: dict) -> dict:
    xs = sorted(lat_ns)
    n = len(xs)

    def p(q: float) -> float:
        return round(xs[min(n - 1, int(q * n))] / 1000.0, 1)

    return {
        "cycles": n,
        "p50_us": p(0.50),
        "p99_us": p(0.99),
        "p999_us": p(0.999),
        "max_us": round(xs[-1] / 1000.0, 1),
        "mean_us": round(sum(xs) / n / 1000.0, 1),
        "overruns": overruns,
        **extra,
    }


def run_variant(name: str, cycles: int, period_ns: int) -> dict:
    from vvdyno_rt.runtime import rtsetup
    from vvdyno_rt.runtime.clock import PeriodicSchedule

    extra: dict = {}
    setup = None
    if name == "cns_slack":
        setup = rtsetup.apply(priority=None, lock_memory=False, gc_freeze=False, dma_latency=False)
    elif name == "cns_rt":
        cpus = [max(os.sched_getaffinity(0))]
        setup = rtsetup.apply(priority=80, cpus=cpus, lock_memory=True, timer_slack_ns=1)
    if setup is not None:
        extra["rt_granted"] = setup.report.granted
        extra["rt_refused"] = setup.report.refused
    lat = array("q", bytes(8 * cycles))
    warm = 200
    if name == "sleep":
        mono, sleep = time.monotonic_ns, time.sleep
        overruns = 0
        d = mono() + period_ns
        for i in range(cycles + warm):
            now = mono()
            if now >= d:  # same no-catch-up rule as PeriodicSchedule
                overruns += 1
                d += ((now - d) // period_ns + 1) * period_ns
            sleep((d - now) / 1e9)
            late = mono() - d
            if i >= warm:
                lat[i - warm] = late
            d += period_ns
    else:
        sched = PeriodicSchedule(period_ns)
        sched.start()
        wait = sched.wait
        for _ in range(warm):
            wait()
        o0 = sched.overruns
        for i in range(cycles):
            lat[i] = wait()
        overruns = sched.overruns - o0
    out = _percentiles(lat, overruns, extra)
    if setup is not None:
        setup.close()
    return out


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cycles", type=int, default=5000)
    ap.add_argument("--period-us", type=int, default=1000)
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args()
    period_ns = a.period_us * 1000
    if a.child:
        print(json.dumps(run_variant(a.child, a.cycles, period_ns)))
        return 0
    results = {"period_us": a.period_us, "cycles": a.cycles}
    for v in a.variants.split(","):
        cp = subprocess.run(
            [sys.executable, __file__, "--child", v, "--cycles", str(a.cycles), "--period-us", str(a.period_us)],
            capture_output=True,
            text=True,
        )
        results[v] = json.loads(cp.stdout) if cp.returncode == 0 else {"error": cp.stderr.strip()[-400:]}
    print(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
