"""The emulated drive latches off on a second DynoCommand sender: U = 0 whatever the commands,
DynoStatus bit 6 set, until no conflict for 1 s and an enable-off command. In-process, python-can virtual bus,
clock injected (the emulator's receive path `_newest_command` and `_publish`, as its realtime loop calls them)."""

import can
import pytest

from vvdyno_rt.bus.codec import Codec

from vvdyno_rt.bus.rx import RxState
from vvdyno_rt.bus.config import CanConfig
from vvdyno_rt.config import Config, PlantConfig
from vvdyno_rt.plant.emulator import DS_FAULT_COMMAND_CONFLICT, Emulator
from vvdyno_rt.runtime.daemon import Daemon
from vvdyno_rt.runtime.supervisor import Fault, State

PERIOD = 1_000_000


def _cfg(channel):
    # the virtual bus stamps frames with the wall clock and these steps run faster: no rate check
    return Config(can=CanConfig(interface="virtual", channel=channel, rate_check_factor=None))


def _drain(bus):
    while bus.recv(0) is not None:
        pass


def test_drive_latches_off_on_a_second_sender_and_needs_enable_off_to_clear():
    ch = "emu-latch"
    cfg = _cfg(ch)
    ebus = can.Bus(interface="virtual", channel=ch)
    ctl_bus = can.Bus(interface="virtual", channel=ch)
    rogue_bus = can.Bus(interface="virtual", channel=ch)
    obs_bus = can.Bus(interface="virtual", channel=ch)
    try:
        emu = Emulator(cfg, PlantConfig(), ebus, Codec(cfg.can))
        ctl, rogue = Codec(cfg.can), Codec(cfg.can)
        obs = RxState(Codec(cfg.can))
        now, last = 1_000_000_000, -(1 << 62)
        applied = []

        def step(u_ctl, enable=True, rogue_u=None):
            nonlocal now, last
            now += PERIOD
            ctl_bus.send(ctl.encode_dyno_command(u_ctl, enable))
            if rogue_u is not None:
                rogue_bus.send(rogue.encode_dyno_command(rogue_u, True))
            _drain(ctl_bus), _drain(rogue_bus)
            u, last = emu._newest_command(now, last)
            applied.append(u)
            emu.steps += 1
            emu._publish()
            _drain(ebus)
            while (m := obs_bus.recv(0)) is not None:
                obs(m)
            return u

        for _ in range(50):
            assert step(0.2) == pytest.approx(0.2, abs=1e-4)
        assert not emu.latched
        # a rogue sends U = +1 every 3rd period with its own counter
        first = None
        for k in range(600):
            step(0.0, True, 1.0 if k % 3 == 0 else None)
            if emu.latched and first is None:
                first = k
        print(f"latched at step {first}; U = +1 applied on {sum(u > 0.99 for u in applied)} steps; "
              f"second_sender {emu.codec.checkers['DynoCommand'].stats.second_sender}")
        assert first is not None and first <= 10  # LATCH_CONFLICTS (3) within 0.25 s; a rogue every 3rd period
        assert all(u == 0.0 for u in applied[50 + first + 1:])
        assert sum(u > 0.99 for u in applied) <= 1  # at most the one frame before the conflict showed
        assert emu.latched and emu.latches == 1 and emu.latched_steps >= 590
        assert obs.dyno_status.fault_bits & DS_FAULT_COMMAND_CONFLICT
        # the rogue is gone, but the controller still commands enable on: latched (no reset without enable low)
        for _ in range(1500):
            assert step(0.3) == 0.0
        assert emu.latched
        # enable off after > 1 s without conflict: cleared; the drive follows again
        assert step(0.0, False) == 0.0 and not emu.latched
        for _ in range(10):
            u = step(0.3)
        assert u == pytest.approx(0.3, abs=1e-4)
        assert obs.dyno_status.fault_bits == 0
        assert emu.latches == 1
    finally:
        for b in (ebus, ctl_bus, rogue_bus, obs_bus):
            b.shutdown()


def test_rogue_command_sender_daemon_faults_and_drive_stays_at_zero():
    """Daemon + emulated drive + a rogue DynoCommand sender on one bus, in lockstep: the daemon faults
    SECOND_CONTROLLER (and sees the drive's fault bit), the drive latches off, no U = +1 applied after."""
    ch = "emu-rogue"
    cfg = _cfg(ch)
    ebus = can.Bus(interface="virtual", channel=ch)
    dbus = can.Bus(interface="virtual", channel=ch)
    rogue_bus = can.Bus(interface="virtual", channel=ch)
    try:
        emu = Emulator(cfg, PlantConfig(), ebus, Codec(cfg.can))
        d = Daemon(cfg, dbus, Codec(cfg.can), autostart=True)
        d._measure_compute = False
        rogue = Codec(cfg.can)
        now, last = 1_000_000_000, -(1 << 62)
        d.start(now)
        applied, states, latched = [], [], []
        for k in range(1000):
            now += PERIOD
            u, last = emu._newest_command(now, last)
            applied.append(u)
            latched.append(emu.latched)
            emu.plant.step(u)
            emu.steps += 1
            emu._publish()
            _drain(ebus)
            states.append(d.tick(now))
            _drain(dbus)
            if k >= 300 and k % 3 == 0:
                rogue_bus.send(rogue.encode_dyno_command(1.0, True))
                _drain(rogue_bus)
        assert states[299] == State.RUNNING  # no false fault on the emulated plant before the rogue
        sup = d.sup
        assert sup.state == State.FAULT and sup.fault == Fault.SECOND_CONTROLLER
        latched_at = latched.index(True)
        n_plus = sum(u > 0.99 for u in applied)
        print(f"daemon {sup.fault.name} {sup.fault_detail}; drive latched at step {latched_at}, latched steps "
              f"{emu.latched_steps}, U = +1 applied on {n_plus} of {len(applied)} steps")
        assert emu.latched and emu.latches == 1 and emu.latched_steps >= 690
        # a rogue frame that carries exactly the next counter is trusted until the genuine one reveals the
        # conflict (the review measured 44 of 691 before the latch)
        assert n_plus <= 2 and all(u == 0.0 for u in applied[latched_at:])
        # the drive's latch bit reached the daemon (DYNO_FAULT, were it not already latched in FAULT)
        assert d.rx.dyno_status.fault_bits & DS_FAULT_COMMAND_CONFLICT
    finally:
        for b in (ebus, dbus, rogue_bus):
            b.shutdown()


def test_a_restarted_controller_does_not_latch_the_drive():
    """A controller that restarts (a systemd restart after the watchdog) starts its counter anew: it collides
    with the old sequence once or twice, which must not latch the drive (it did: the restarted daemon found the
    drive latched, faulted DYNO_FAULT and never became READY). Restarts at every counter offset."""
    ch = "emu-restart"
    cfg = _cfg(ch)
    ebus = can.Bus(interface="virtual", channel=ch)
    ctl_bus = can.Bus(interface="virtual", channel=ch)
    try:
        emu = Emulator(cfg, PlantConfig(), ebus, Codec(cfg.can))
        now, last = 1_000_000_000, -(1 << 62)
        for offset in range(16):
            ctl = Codec(cfg.can)  # a new process: its counter starts at the codec's initial value
            for _ in range(30 + offset):
                now += PERIOD
                ctl_bus.send(ctl.encode_dyno_command(0.2, True))
                _drain(ctl_bus)
                u, last = emu._newest_command(now, last)
            assert not emu.latched, (offset, emu.codec.checkers["DynoCommand"].stats.second_sender)
            now += 300_000_000  # the restart takes a while: the drive's timeout, then the new start
        assert u == pytest.approx(0.2, abs=1e-4)
    finally:
        for b in (ebus, ctl_bus):
            b.shutdown()


def test_the_physics_goes_on_while_the_emulator_is_late(monkeypatch):
    """A realtime emulator that wakes whole periods late (starved, a GC pause) steps the plant through them with the
    newest command: the plant's time stays the wall clock's (a real shaft does not wait for its torque cell's
    frames), the cell is published once for the newest state; more than CATCH_UP_MAX_STEPS at once are frozen and
    counted. The schedule is scripted: wake 100 comes 49 periods late, wake 200 5000 periods late."""
    import vvdyno_rt.plant.emulator as em

    class Scripted:
        def __init__(self, period_ns):
            self.period_ns, self.wakes, self.last_skipped, self.overruns = period_ns, 0, 0, 0
            self.now = 1_000_000_000

        def start(self):
            pass

        def wait(self):
            self.wakes += 1
            self.last_skipped = {100: 49, 200: 5000}.get(self.wakes, 0)
            self.overruns += bool(self.last_skipped)
            self.now += (1 + self.last_skipped) * self.period_ns
            return 0

    sched = {}

    def make(period_ns):
        sched["s"] = s = Scripted(period_ns)
        return s

    monkeypatch.setattr(em, "PeriodicSchedule", make)
    monkeypatch.setattr(em.time, "monotonic_ns", lambda: sched["s"].now if "s" in sched else 0)
    ch = "emu-catch-up"
    cfg = _cfg(ch)
    ebus = can.Bus(interface="virtual", channel=ch)
    obs_bus = can.Bus(interface="virtual", channel=ch)
    try:
        emu = Emulator(cfg, PlantConfig(), ebus, Codec(cfg.can))
        out = emu.run(duration_s=2.0)
        s = sched["s"]
        assert out["steps"] == 2000
        assert out["caught_up_steps"] == 49 + em.CATCH_UP_MAX_STEPS
        assert out["frozen_steps"] == 5000 - em.CATCH_UP_MAX_STEPS
        assert s.wakes == 2000 - out["caught_up_steps"]
        assert emu.plant.t == pytest.approx(2000 * cfg.loop.dt_s)
        cells = 0
        while (m := obs_bus.recv(0)) is not None:
            cells += m.arbitration_id == 0x10
        assert cells == s.wakes  # one TorqueCell per wake-up, not per caught-up step
    finally:
        ebus.shutdown()
        obs_bus.shutdown()
