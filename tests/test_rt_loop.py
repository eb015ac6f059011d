"""The daemon's tick (clock injected) on a python-can virtual bus: a long loop stall while RUNNING faults at
once and the command goes safe (the drive ran without commands; catching up would slam the dyno)."""

import can

from vvdyno_rt.bus.codec import Codec
from vvdyno_rt.bus.config import CanConfig
from vvdyno_rt.config import Config
from vvdyno_rt.rt.loop import Daemon
from vvdyno_rt.supervisor import Fault, State


def test_a_stall_longer_than_max_stall_periods_faults_and_commands_safe():
    # the virtual bus stamps frames with the wall clock, and this test runs 300 ticks in milliseconds: no rate check
    cfg = Config(can=CanConfig(interface="virtual", channel="stall", rate_check_factor=None))
    feeder = can.Bus(interface="virtual", channel="stall-test", receive_own_messages=False)
    bus = can.Bus(interface="virtual", channel="stall-test", receive_own_messages=False)
    try:
        codec, enc = Codec(cfg.can), Codec(cfg.can)
        d = Daemon(cfg, bus, codec, autostart=True)
        d._measure_compute = False
        now = 1_000_000_000
        d.start(now)
        period = 1_000_000

        n = [0]

        def feed(now_ns):  # TorqueCell every period, DynoStatus every 10 (their DBC cycle times)
            msgs = [*enc.encode_cell(100.0, 20.0)] + ([enc.encode_dyno_status(1.45e7, 0.0, 0)] if n[0] % 10 == 0 else [])
            n[0] += 1
            for m in msgs:
                m.timestamp = now_ns * 1e-9
                feeder.send(m)
            while feeder.recv(0) is not None:
                pass

        state = None
        for _ in range(200):
            now += period
            feed(now)
            state = d.tick(now)
        assert state == State.RUNNING
        # a 30-period stall: still RUNNING
        now += 31 * period
        feed(now)
        assert d.tick(now, skipped=30) == State.RUNNING
        # a 60-period stall (> max_stall_periods = 50): FAULT, OVERRUN, and the command sent is the safe one
        now += 61 * period
        feed(now)
        assert d.tick(now, skipped=60) == State.FAULT
        assert d.sup.fault == Fault.OVERRUN and d.sup.fault_detail == {"stalled_ms": 60.0}
        cmd = codec.messages["DynoCommand"].decode(d.last_command.data)
        assert cmd["DC_U"] == cfg.controller.limits.safe_u and cmd["DC_Enable"] == 0
    finally:
        feeder.shutdown()
        bus.shutdown()
