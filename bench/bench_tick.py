"""Per-tick cost of the daemon's real tick (Daemon.tick: drain with decode + E2E check, the Reading, the
supervised controller step, encode + send DynoCommand, the telemetry Sample into the shared-memory ring), and its
ratio to a bare recv+send echo on the same bus, same run.

    python bench/bench_tick.py [--ticks N] [--interface virtual|socketcan] [--channel vcan0] [-c YAML ...] [--set k=v]
A feeder bus injects one TorqueCell frame per tick (and a DynoStatus every 10); the daemon is autostarted and
RUNNING before the timed ticks. Prints one JSON object (microseconds, medians and p99). To compare two trees in
one run: PYTHONPATH=<other checkout> python bench/bench_tick.py (it finds the daemon in either layout).
"""

import argparse
import json
import time

import can
import numpy as np

from vvdyno_rt.bus.codec import Codec
from vvdyno_rt.config import Config, load_config
from vvdyno_rt.telemetry.rundb import SAMPLE_COLUMNS
from vvdyno_rt.telemetry.ring import SampleRing

from vvdyno_rt.runtime.daemon import Daemon


def open_pair(interface: str, channel: str):
    kw = {"interface": interface, "channel": channel}
    if interface == "virtual":
        kw["receive_own_messages"] = False
    return can.Bus(**kw), can.Bus(**kw)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--ticks", type=int, default=20000)
    ap.add_argument("--interface", default="virtual")
    ap.add_argument("--channel", default="bench-tick")
    ap.add_argument("-c", "--config", action="append", default=[], help="layered YAML (default: the embedded one)")
    ap.add_argument("--set", action="append", default=[], help="dotted.path=value")
    a = ap.parse_args()
    base = load_config(a.config, a.set) if (a.config or a.set) else Config()
    # the feeder runs faster than the 1 ms nominal period: no arrival-rate check; the fed shaft does not follow the
    # virtual vehicle (the controller saturates): the saturation fault waits 59 s (within its bound), so every timed tick is a RUNNING one (--ticks up to ~50000)
    cfg = base.model_copy(update={"can": base.can.model_copy(update={"rate_check_factor": None}),
                                  "supervisor": base.supervisor.model_copy(update={"saturation_hold_s": 59.0})})
    feeder, bus = open_pair(a.interface, a.channel)
    feed_codec, codec = Codec(), Codec(cfg.can)
    ring = SampleRing.create(len(SAMPLE_COLUMNS), 1 << 16)
    d = Daemon(cfg, bus, codec, push_sample=ring.push, autostart=True)
    d._measure_compute = False  # noqa: SLF001 - the bench times the tick from outside
    n = a.ticks
    period = int(cfg.loop.dt_s * 1e9)
    now = time.monotonic_ns()
    d.start(now)
    w, tm = 50.0, 20.0
    tick_us = np.zeros(n)
    clock = time.perf_counter_ns
    warm = 200
    for k in range(n + warm):
        feeder.send(feed_codec.encode_torque_cell(w, tm))
        if k % 10 == 0:
            feeder.send(feed_codec.encode_dyno_status(cfg.rig.dp_nominal_pa, -0.1, 0))
        if k % 4096 == 0:
            ring.pop_batch(1 << 16)  # the logger's side, off the clock
        now += period
        t0 = clock()
        d.tick(now)
        t1 = clock()
        if k >= warm:
            tick_us[k - warm] = (t1 - t0) * 1e-3
        while feeder.recv(0) is not None:  # keep the feeder's queue empty (off the clock)
            pass
    state = d.sup.state.name
    if state != "RUNNING":
        raise SystemExit(f"bench_tick: the daemon is {state} ({d.sup.fault.name}, {d.sup.fault_detail}), not RUNNING")
    # bare echo on the same pair: recv(0) of one frame + send of a prebuilt frame
    echo = np.zeros(n)
    pre = codec.encode_dyno_command(0.0, False)
    for k in range(n):
        feeder.send(pre)
        t0 = clock()
        bus.recv(0)
        bus.send(pre)
        echo[k] = (clock() - t0) * 1e-3
        while feeder.recv(0) is not None:
            pass
    out = {"interface": a.interface, "config": a.config, "set": a.set, "ticks": n, "daemon": Daemon.__module__, "state_during": state,
           "tick_p50_us": float(np.percentile(tick_us, 50)), "tick_p99_us": float(np.percentile(tick_us, 99)),
           "echo_p50_us": float(np.percentile(echo, 50)), "echo_p99_us": float(np.percentile(echo, 99))}
    out["tick_over_echo_p50"] = out["tick_p50_us"] / out["echo_p50_us"]
    out["rx_rejected"] = codec.rx_stats().rejected
    ring.close()
    feeder.shutdown()
    bus.shutdown()
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
