"""Per-tick cost split of the daemon's loop, and its ratio to a bare recv+send echo on the same bus, same run.

    python bench/bench_tick.py [--ticks N] [--interface virtual|socketcan] [--channel vcan0]
A feeder bus injects one TorqueCell frame per tick (and a DynoStatus every 10); the measured side runs the
daemon's stages with the real objects: drain (with decode + E2E check), supervise, controller step,
encode DynoCommand, send, telemetry ring push. Prints one JSON object (microseconds, medians and p99).
"""

import argparse
import json
import time

import can
import numpy as np

from vvdyno_rt.bus.codec import Codec, DrainStats, RxState, drain
from vvdyno_rt.config import Config
from vvdyno_rt.control.core import Controller
from vvdyno_rt.rundb import SAMPLE_COLUMNS
from vvdyno_rt.supervisor import Supervisor
from vvdyno_rt.telemetry.ring import SampleRing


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
    a = ap.parse_args()
    cfg = Config()
    feeder, bus = open_pair(a.interface, a.channel)
    # the feeder runs faster than the 1 ms nominal period: no arrival-rate check here
    from vvdyno_rt.bus.config import CanConfig

    feed_codec, codec = Codec(), Codec(CanConfig(rate_check_factor=None))
    rx = RxState(codec)
    ds = DrainStats()
    ctl = Controller.from_config(cfg)
    sup = Supervisor(cfg.supervisor.model_copy(update={"autostart": True}), cfg.loop.dt_s)
    ring = SampleRing.create(len(SAMPLE_COLUMNS), 1 << 16)
    n = a.ticks
    seg = {k: np.zeros(n) for k in ("drain", "supervise", "step", "encode", "send", "ring_push", "tick")}
    clock = time.perf_counter_ns
    w, tm = 50.0, 20.0
    ctl.reset(w, tm, cfg.rig.dp_nominal_pa)
    row = [0.0] * len(SAMPLE_COLUMNS)
    for k in range(n):
        feeder.send(feed_codec.encode_torque_cell(w, tm))
        if k % 10 == 0:
            feeder.send(feed_codec.encode_dyno_status(cfg.rig.dp_nominal_pa, -0.1, 0))
        if k % 4096 == 0:
            ring.pop_batch(1 << 16)  # the logger's side, off the clock
        t0 = clock()
        drain(bus, rx, 64, stats=ds)
        t1 = clock()
        if rx.cell is not None:
            w_m, t_m = rx.cell
        else:
            w_m, t_m = w, tm
        sup.update(k * 1e-3, sensor_age_s=0.0, w=w_m, t_meas=t_m, enable=True)
        t2 = clock()
        u = ctl.step(w_m, t_m, cfg.rig.dp_nominal_pa)
        t3 = clock()
        msg = codec.encode_dyno_command(u, True)
        t4 = clock()
        bus.send(msg)
        t5 = clock()
        ring.push((k, k * 1e-3, w_m, ctl.w_v, t_m, ctl.t_veh_hat, ctl.t_ff, ctl.u_ff, ctl.u_fb, u, 1.4e7, 2, 0, 1000.0, 50.0,
                   float("nan"), float("nan"), float("nan"), float("nan")))
        t6 = clock()
        for name, d in (("drain", t1 - t0), ("supervise", t2 - t1), ("step", t3 - t2), ("encode", t4 - t3),
                        ("send", t5 - t4), ("ring_push", t6 - t5), ("tick", t6 - t0)):
            seg[name][k] = d * 1e-3
        while feeder.recv(0) is not None:  # keep the feeder's queue empty (off the clock)
            pass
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
    out = {"interface": a.interface, "ticks": n}
    for name, v in seg.items():
        out[f"{name}_p50_us"] = float(np.percentile(v, 50))
        out[f"{name}_p99_us"] = float(np.percentile(v, 99))
    out["echo_p50_us"] = float(np.percentile(echo, 50))
    out["echo_p99_us"] = float(np.percentile(echo, 99))
    out["tick_over_echo_p50"] = out["tick_p50_us"] / out["echo_p50_us"]
    out["rx_rejected"] = codec.rx_stats().rejected
    ring.close()
    feeder.shutdown()
    bus.shutdown()
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
