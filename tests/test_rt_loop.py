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


def test_control_requests_authenticated_and_alive_on_the_daemon(control_key):
    """Review item 3 on the daemon's tick: a fresh client's unauthenticated enable (valid E2E: the data IDs are
    public) used to take READY -> RUNNING, forever. Now it is refused and counted; an authenticated enable
    starts it; a replayed one is refused; an enable not refreshed for enable_timeout_ms drops RUNNING to READY
    with the safe command."""
    from vvdyno_rt.bus.codec import ControlClient

    key_file, key = control_key
    cfg = Config(can=CanConfig(interface="virtual", channel="auth", rate_check_factor=None, control_key_file=key_file),
                 supervisor={"enable_timeout_ms": 100.0})
    feeder = can.Bus(interface="virtual", channel="auth-test", receive_own_messages=False)
    bus = can.Bus(interface="virtual", channel="auth-test", receive_own_messages=False)
    events = []
    try:
        codec, enc = Codec(cfg.can), Codec(cfg.can)
        d = Daemon(cfg, bus, codec, autostart=False, push_event=lambda *e: events.append(e))
        d._measure_compute = False
        now = [1_000_000_000]
        d.start(now[0])

        def run(ticks, *extra):
            for m in extra:
                feeder.send(m)
            st = None
            for _ in range(ticks):
                now[0] += 1_000_000
                for m in enc.encode_cell(1.0, 2.0):
                    feeder.send(m)
                st = d.tick(now[0])
            return st

        assert run(50) == State.READY
        # the reproduction: refused, counted, an event, no state change
        assert run(30, enc.encode_control_request(True, False)) == State.READY
        rx = codec.rx_stats()
        assert rx.auth_failed == 1 and rx.accepted > 0
        assert any(e[2] == "control_refused" for e in events)
        # authenticated: RUNNING
        cl = ControlClient(enc, key)
        first = cl.request(True)
        assert run(5, first) == State.RUNNING
        # refreshed every 50 ms: stays RUNNING for 0.5 s
        for _ in range(10):
            assert run(50, cl.request(True)) == State.RUNNING
        # a recorded enable replayed (E2E history forgotten, as after a gap): refused as stale freshness
        codec.reset_rx()
        assert run(1, can.Message(arbitration_id=first.arbitration_id, data=bytes(first.data), is_extended_id=False)) \
            == State.RUNNING
        assert codec.rx_stats().freshness_failed == 1
        # no refresh: READY within enable_timeout_ms (+ a tick), with the safe command
        assert run(60) == State.READY
        cmd = codec.messages["DynoCommand"].decode(d.last_command.data)
        assert cmd["DC_U"] == cfg.controller.limits.safe_u and cmd["DC_Enable"] == 0
        run(20)
        assert any(e[2] == "enable_expired" for e in events), events
        assert d.summary()["rx"]["auth_failed"] == 1
    finally:
        feeder.shutdown()
        bus.shutdown()
