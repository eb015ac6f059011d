"""The daemon's tick (clock injected) on a python-can virtual bus: after any loop gap the first command is the
safe one and the controller restarts bumplessly; a stall of max_stall_periods while RUNNING faults at once
(the drive ran without commands; catching up would slam the dyno); a dead logger or a full telemetry ring is
the TELEMETRY fault, with the safe command and the fault code on the bus."""

import can
import pytest

from vvdyno_rt.bus.codec import Codec
from vvdyno_rt.bus.config import CanConfig
from vvdyno_rt.config import Config
from vvdyno_rt.runtime.clock import PeriodicSchedule
from vvdyno_rt.runtime.daemon import Daemon
from vvdyno_rt.runtime.supervisor import Fault, State

PERIOD = 1_000_000


class Bench:
    """A Daemon on a virtual bus, fed a TorqueCell every period and a DynoStatus every 10, clock injected."""

    def __init__(self, name: str, layers=(), **daemon_kw):
        # the virtual bus stamps frames with the wall clock and these tests run ticks in microseconds: no rate check
        can_cfg = CanConfig(interface="virtual", channel=name, rate_check_factor=None)
        if layers:  # config files (e.g. the noise-aware layer) under the bench's bus
            from vvdyno_rt.config import load_config

            self.cfg = load_config(list(layers)).model_copy(update={"can": can_cfg})
        else:
            self.cfg = Config(can=can_cfg)
        self.feeder = can.Bus(interface="virtual", channel=name, receive_own_messages=False)
        self.bus = can.Bus(interface="virtual", channel=name, receive_own_messages=False)
        self.codec, self.enc = Codec(self.cfg.can), Codec(self.cfg.can)
        self.events: list[tuple] = []
        self.d = Daemon(self.cfg, self.bus, self.codec, autostart=True,
                        push_event=lambda *e: self.events.append(e), **daemon_kw)
        self.d._measure_compute = False
        self.now = 1_000_000_000
        self.d.start(self.now)
        self.n = 0
        self.w = 100.0
        # the cell reads the road load at w: the virtual vehicle cruises at w, a steady state for the loop
        self.t = self.d.ctl.vehicle.road.torque(self.w)

    def feed(self, cell: bool = True, periods: int = 1) -> None:
        """This tick's frames after `periods` periods: the drive kept sending its status through a loop gap (our
        process was stalled, not the drive), so a status is due when a multiple of 10 periods has passed."""
        msgs = [*self.enc.encode_cell(self.w, self.t)] if cell else []
        if self.n // 10 != (self.n + periods) // 10 or self.n == 0:
            msgs.append(self.enc.encode_dyno_status(1.45e7, 0.0, 0))
        self.n += periods
        for m in msgs:
            m.timestamp = self.now * 1e-9
            self.feeder.send(m)
        while self.feeder.recv(0) is not None:
            pass

    def tick(self, gap_periods: int = 0, cell: bool = True) -> State:
        self.now += (1 + gap_periods) * PERIOD
        self.feed(cell, 1 + gap_periods)
        return self.d.tick(self.now, skipped=gap_periods)

    def command(self) -> dict:
        return self.codec.messages["DynoCommand"].decode(self.d.last_command.data)

    def close(self) -> None:
        self.feeder.shutdown()
        self.bus.shutdown()


@pytest.fixture
def bench(request):
    b = Bench(request.node.name[:40])
    yield b
    b.close()


def test_a_stall_longer_than_max_stall_periods_faults_and_commands_safe(bench):
    for _ in range(200):
        state = bench.tick()
    assert state == State.RUNNING
    # a 60-period stall (> max_stall_periods = 50): FAULT at once, OVERRUN, and the command sent is the safe one
    assert bench.tick(gap_periods=60) == State.FAULT
    assert bench.d.sup.fault == Fault.OVERRUN and bench.d.sup.fault_detail == {"stalled_ms": 60.0}
    cmd = bench.command()
    assert cmd["DC_U"] == bench.cfg.controller.limits.safe_u and cmd["DC_Enable"] == 0


@pytest.mark.parametrize("gap", [3, 30, 49])
def test_the_first_command_after_a_gap_is_safe_then_the_controller_restarts_bumplessly(bench, gap):
    for _ in range(1500):
        bench.tick()
    bench.d.ctl.theta = [1.2, 0.9]  # as if learned on this rig (a fresh start would begin again at 1, 1)
    for _ in range(300):
        bench.tick()
    u_before, theta = bench.d.ctl.u, list(bench.d.ctl.theta)
    bench.w = 100.5  # the shaft moved during the gap (the drive held or dropped the command)
    assert bench.tick(gap_periods=gap) == State.READY
    cmd = bench.command()
    assert cmd["DC_U"] == 0.0 and cmd["DC_Enable"] == 0, cmd
    ev = [e for e in bench.events + bench.d.sup.drain_events() if e[2] == "state"]
    assert ev[-1][3]["reason"] == "gap" and ev[-1][3]["gap_ms"] == float(gap), ev
    # next tick: RUNNING again, restarted from the shaft (w_v = w): the feedback starts from zero error, no
    # catch-up slam (the review's repro: u_fb -1.77 and U = -1 on the first tick after a 200 ms SIGSTOP)
    assert bench.tick() == State.RUNNING
    assert bench.d.ctl.last.w_v == pytest.approx(bench.w, abs=1.0)
    assert abs(bench.d.ctl.last.u_fb) < 0.02, bench.d.ctl.last.u_fb
    # the inversion resumes from the swashplate where it was (near the last command), the learned gains kept
    assert abs(bench.command()["DC_U"] - u_before) < 0.1, (bench.command(), u_before)
    assert bench.d.ctl.theta == pytest.approx(theta, abs=1e-3) and theta[0] > 1.15


def test_a_gap_shorter_than_gap_safe_periods_carries_on(bench):
    for _ in range(200):
        bench.tick()
    assert bench.tick(gap_periods=2) == State.RUNNING
    assert bench.command()["DC_Enable"] == 1


@pytest.mark.parametrize("periods, state", [(20, State.READY), (60, State.FAULT)])
def test_a_stop_after_the_wake_up_is_a_gap_by_the_clock(bench, periods, state):
    """Seen in CI on 2026-12-16: a SIGSTOP that lands after the schedule's wake-up and before the tick reads the clock
    leaves skipped = 0 although 20 ms passed, and that tick sent a RUNNING command (U -0.13, enable 1). In timer
    mode (run() sets the late-send limit) the gap is what the clock says since the last tick: the safe command,
    and a stop past max_stall_periods is the OVERRUN fault, as a stop inside the sleep is."""
    bench.d._gap_by_clock = True  # as run() sets it in timer mode
    for _ in range(300):
        st = bench.tick()
    assert st == State.RUNNING
    bench.now += periods * PERIOD  # stopped for that long after the wake-up: the schedule saw nothing
    assert bench.tick(gap_periods=0) == state
    cmd = bench.command()
    assert cmd["DC_U"] == 0.0 and cmd["DC_Enable"] == 0, cmd
    if state == State.READY:
        ev = [e for e in bench.events + bench.d.sup.drain_events() if e[2] == "state"]
        assert ev[-1][3]["reason"] == "gap" and ev[-1][3]["gap_ms"] == float(periods), ev
        assert bench.tick() == State.RUNNING  # then the bumpless restart, as after any gap
    else:
        assert bench.d.sup.fault == Fault.OVERRUN


def test_a_late_wake_up_is_a_gap_not_only_lateness():
    """The repro of the review: SIGSTOP while asleep -> the schedule woke 200 periods late; it must say so."""
    clock = [0]

    class Sleeper:  # the process was stopped inside the sleep: it wakes 200 ms after the deadline
        use_clock_nanosleep = False

        def sleep_until(self, d):
            clock[0] = d + 200 * PERIOD + 1234

    s = PeriodicSchedule(PERIOD, clock=lambda: clock[0])
    s._sleeper = Sleeper()
    s.start(0)
    late = s.wait()
    assert late == 200 * PERIOD + 1234  # the jitter statistics keep the full lateness
    assert s.last_skipped == 200 and s.missed_deadlines == 200 and s.overruns == 1 and s.consecutive_overruns == 1
    assert s.deadline_ns == 202 * PERIOD  # the grid moved on: no burst of catch-up ticks
    s._sleeper = type("On", (), {"sleep_until": lambda self, d: clock.__setitem__(0, d)})()
    s.wait()
    assert s.last_skipped == 0 and s.consecutive_overruns == 0


@pytest.mark.parametrize("how", ["logger died", "ring full"])
def test_telemetry_loss_is_the_telemetry_fault_with_the_safe_command(how):
    alive = [True]
    pushed = [0]

    def push(_values):
        pushed[0] += 1
        return not (how == "ring full" and pushed[0] > 250)

    b = Bench("telemetry-" + how.replace(" ", "-"), push_sample=push,
              telemetry_alive=(lambda: alive[0]) if how == "logger died" else None)
    try:
        for _ in range(240):
            assert b.tick() in (State.WAIT_SENSORS, State.READY, State.RUNNING)
        assert b.d.sup.state == State.RUNNING
        alive[0] = False
        states = [b.tick() for _ in range(30)]
        assert states[-1] == State.FAULT and b.d.sup.fault == Fault.TELEMETRY, (states, b.d.sup.fault)
        assert states.index(State.FAULT) <= 2 * b.cfg.loop.status_every_n
        cmd = b.command()
        assert cmd["DC_U"] == 0.0 and cmd["DC_Enable"] == 0
        # and the automation system sees why: ControllerStatus carries code 11
        b.d.io.send = lambda m, _s=b.d.io.send: (setattr(b, "last_status", m) if m.arbitration_id == 0x030 else None, _s(m))[1]
        for _ in range(b.cfg.loop.status_every_n + 1):
            b.tick()
        st = b.codec.messages["ControllerStatus"].decode(b.last_status.data, decode_choices=False)
        assert st["CS_FaultCode"] == int(Fault.TELEMETRY) == 11 and st["CS_State"] == int(State.FAULT)
    finally:
        b.close()


def test_control_requests_authenticated_and_alive_on_the_daemon(control_key):
    """Review item 3 on the daemon's tick: a fresh client's unauthenticated enable (valid E2E: the data IDs are
    public) used to take READY -> RUNNING, forever. Now it is refused and counted; an authenticated enable
    starts it; a replayed one is refused; an enable not refreshed for enable_timeout_ms drops RUNNING to READY
    with the safe command."""
    from vvdyno_rt.bus.auth import ControlClient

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
                if now[0] // 1_000_000 % 10 == 0:  # the drive's status every 10 ms
                    feeder.send(enc.encode_dyno_status(1.45e7, 0.0, 0))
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
