"""Drive supervision (docs/supervisor.md#faults): the drive's status (DynoStatus) is the only path of its pressure,
its fault bits and its emergency stop, so a drive that falls silent is fault DRIVE_STALE, and the fault bits the
DYNO_FAULT event carries are named. The supervisor alone, the offline sim (the plant config injects the silence
and the bits), the daemon's tick on a bus, and the emulator and the daemon as two processes over the hub."""

from __future__ import annotations

import math
import time

import can
import numpy as np
import pytest

from vvdyno_rt.bus.codec import Codec
from vvdyno_rt.bus.config import CanConfig
from vvdyno_rt.config import Config, PlantConfig, SupervisorConfig
from vvdyno_rt.flags import DYNO_FAULT_BITS, Fault, State, dyno_fault_names
from vvdyno_rt.offline import sim
from vvdyno_rt.runtime.daemon import Daemon
from vvdyno_rt.runtime.supervisor import DRIVE_STALE_CYCLES, Supervisor, drive_stale_limit_ms
from vvdyno_rt.runtime.tick import Reading
from vvdyno_rt.telemetry.rundb import read_events, read_samples

DT = 1e-3
PERIOD = 1_000_000  # ns


def _faults(events):
    return [d for _, _, e, d in events if e == "fault"]


# ------------------------------------------------------------------------------------------ the limit
def test_the_limit_is_derived_from_the_dbc_cycle_time_unless_set():
    cfg = SupervisorConfig()
    assert drive_stale_limit_ms(cfg, 10) == DRIVE_STALE_CYCLES * 10 == 30  # max(3 x 10, 5 + 10)
    # a wide cell limit (a slow loop, the hub) widens the drive's: the same frames arrive just as late
    assert drive_stale_limit_ms(SupervisorConfig(stale_ms=200.0), 10) == 210.0
    assert drive_stale_limit_ms(SupervisorConfig(drive_stale_ms=55.0), 10) == 55.0
    # a DynoStatus without a cycle time in its DBC: an assumed 100 ms cycle
    assert drive_stale_limit_ms(cfg, None) == drive_stale_limit_ms(cfg, 0) == 300.0
    # the daemon takes the cycle time from the catalogue it loaded
    codec = Codec(CanConfig(interface="virtual", channel="drive-limit"))
    assert codec.messages["DynoStatus"].cycle_time == 10


def test_a_drive_limit_beyond_its_protective_bound_is_refused_unless_acknowledged():
    from vvdyno_rt.errors import ConfigError
    from vvdyno_rt.config import load_config

    with pytest.raises(ConfigError) as e:
        load_config([], ["supervisor.drive_stale_ms=5000"])
    assert "supervisor.drive_stale_ms" in str(e.value) and "1000" in str(e.value)
    cfg = load_config([], ["supervisor.drive_stale_ms=5000", "supervisor.unsafe_acknowledge=[drive_stale_ms]"])
    assert cfg.supervisor.drive_stale_ms == 5000.0


# ------------------------------------------------------------------------------------------ the supervisor
def _sup(**kw) -> Supervisor:
    cfg = SupervisorConfig(autostart=True, tare=False, **kw)
    return Supervisor(cfg, DT, drive_stale_s=drive_stale_limit_ms(cfg, 10) / 1000.0)


def _run(sup, r, t0, n):
    t = t0
    for _ in range(n):
        t += DT
        sup.step(t, r)
    return t


def test_no_drive_status_yet_waits_and_a_silent_drive_faults_with_its_age_and_limit():
    sup = _sup()
    r = Reading(w=10.0, drive_age_s=math.inf)  # the cell is fresh, the drive has said nothing yet
    t = _run(sup, r, 0.0, 200)
    assert sup.state == State.WAIT_SENSORS and sup.fault == Fault.NONE  # waiting is not a fault
    r.drive_age_s = 0.0
    t = _run(sup, r, t, 20)
    assert sup.state == State.RUNNING
    r.drive_age_s = 0.030  # at the limit: still fresh
    t = _run(sup, r, t, 1)
    assert sup.state == State.RUNNING
    r.drive_age_s = 0.031
    t = _run(sup, r, t, 1)
    assert sup.state == State.FAULT and sup.fault == Fault.DRIVE_STALE
    assert sup.command(0.7) == 0.0  # the safe command, whatever the controller says
    f = _faults(sup.drain_events())[-1]
    assert f["fault"] == "DRIVE_STALE" and f["code"] == 15 and f["age_ms"] == 31.0 and f["limit_ms"] == 30.0


def test_a_reset_is_refused_while_the_drive_is_silent_and_accepted_once_it_speaks():
    sup = _sup()
    r = Reading(w=0.0)
    t = _run(sup, r, 0.0, 20)
    assert sup.state == State.RUNNING
    r.drive_age_s = 1.0
    t = _run(sup, r, t, 1)
    assert sup.fault == Fault.DRIVE_STALE
    sup.drain_events()
    r.reset = True
    t = _run(sup, r, t, 1)
    r.reset = False
    t = _run(sup, r, t, 1)
    refused = [d for _, _, e, d in sup.drain_events() if e == "reset_refused"]
    assert sup.state == State.FAULT and refused and "drive's status" in refused[0]["reason"]
    r.drive_age_s = 0.0
    r.reset = True
    t = _run(sup, r, t, 1)
    assert sup.state == State.WAIT_SENSORS
    r.reset = False
    _run(sup, r, t, 20)
    assert sup.state == State.RUNNING


def test_the_dyno_fault_names_the_emergency_stop_bit():
    assert dyno_fault_names(0x20) == ["emergency stop"]
    assert dyno_fault_names(0x21) == ["overpressure", "emergency stop"]
    assert len(DYNO_FAULT_BITS) == 8  # DS_FaultBits is 8 bits wide (dbc/vvdyno.dbc), each one named
    sup = _sup()
    r = Reading(w=0.0)
    t = _run(sup, r, 0.0, 20)
    r.dyno_fault_bits = 0x20
    t = _run(sup, r, t, 1)
    f = _faults(sup.drain_events())[-1]
    assert sup.fault == Fault.DYNO_FAULT and f["bits"] == 0x20 and f["names"] == ["emergency stop"]
    r.reset = True
    _run(sup, r, t, 1)
    refused = [d for _, _, e, d in sup.drain_events() if e == "reset_refused"]
    assert refused and "emergency stop" in refused[0]["reason"]


# ------------------------------------------------------------------------------------------ offline
def test_offline_a_silent_drive_faults_drive_stale_after_its_limit(tmp_path):
    cfg = Config()
    pc = PlantConfig.model_validate({"faults": {"drive_status_silent_from_s": 2.0}})
    res = sim.run(cfg, pc, duration_s=3.0, db_path=tmp_path / "d.sqlite")
    assert res.fault == "DRIVE_STALE" and res.final_state == "FAULT"
    s = read_samples(res.db)
    st, u, t = s["state"].astype(int), s["u"], s["t_s"]
    i = int(np.argmax(st == State.FAULT))
    assert State.RUNNING in st[:i]
    # the plant steps from the first tick on: silent from plant t = 2 s, the fault 30 ms (the limit) later
    assert t[i] - t[0] == pytest.approx(2.0 + 0.030, abs=2 * DT)
    assert np.all(st[i:] == State.FAULT) and np.all(u[i:] == cfg.controller.limits.safe_u)
    f = _faults(read_events(res.db))[0]
    assert f["fault"] == "DRIVE_STALE" and f["limit_ms"] == 30.0


def test_offline_the_emergency_stop_bit_is_a_named_fault(tmp_path):
    pc = PlantConfig.model_validate({"faults": {"drive_fault_bits": 32, "drive_fault_from_s": 1.0}})
    res = sim.run(Config(), pc, duration_s=2.0, db_path=tmp_path / "e.sqlite")
    assert res.fault == "DYNO_FAULT"
    f = _faults(read_events(res.db))[0]
    assert f["names"] == ["emergency stop"] and f["bits"] == 32


def test_offline_without_injection_the_numbers_do_not_change():
    """The default sim has no drive to fall silent: the limit is not in play (the same metrics as before)."""
    a = sim.run(Config(), PlantConfig(), duration_s=2.0)
    pc = PlantConfig.model_validate({"faults": {"drive_status_silent_from_s": 1e6}})  # injected, never reached
    b = sim.run(Config(), pc, duration_s=2.0)
    assert a.fault == b.fault == "NONE"
    wall = {"wall_s", "realtime_factor"}
    assert {k: v for k, v in a.metrics.items() if k not in wall} == {k: v for k, v in b.metrics.items() if k not in wall}


# ------------------------------------------------------------------------------------------ the daemon's tick
class DriveBench:
    """A Daemon on a virtual bus, clock injected: a TorqueCell every period, DynoStatus every 10 while `drive`."""

    def __init__(self, name: str):
        can_cfg = CanConfig(interface="virtual", channel=name, rate_check_factor=None)
        self.cfg = Config(can=can_cfg).model_copy(update={"supervisor": SupervisorConfig(tare=False)})
        self.feeder = can.Bus(interface="virtual", channel=name, receive_own_messages=False)
        self.bus = can.Bus(interface="virtual", channel=name, receive_own_messages=False)
        self.codec, self.enc = Codec(can_cfg), Codec(can_cfg)
        self.events: list[tuple] = []
        self.d = Daemon(self.cfg, self.bus, self.codec, autostart=True, push_event=lambda *e: self.events.append(e))
        self.d._measure_compute = False
        self.now = 1_000_000_000
        self.d.start(self.now)
        self.n = 0
        self.drive = True

    def tick(self) -> State:
        self.now += PERIOD
        msgs = [*self.enc.encode_cell(0.0, 0.0)]
        if self.drive and self.n % 10 == 0:
            msgs.append(self.enc.encode_dyno_status(1.45e7, 0.0, 0))
        self.n += 1
        for m in msgs:
            self.feeder.send(m)
        while self.feeder.recv(0) is not None:
            pass
        return self.d.tick(self.now)

    def command(self) -> dict:
        return self.codec.messages["DynoCommand"].decode(self.d.last_command.data)

    def close(self) -> None:
        self.feeder.shutdown()
        self.bus.shutdown()


def test_the_daemon_waits_for_the_drive_then_faults_when_it_falls_silent():
    b = DriveBench("drive-stale")
    try:
        b.drive = False
        for _ in range(100):
            assert b.tick() == State.WAIT_SENSORS  # a drive that never spoke: no start
        assert b.command()["DC_Enable"] == 0
        b.drive = True
        for _ in range(30):
            b.tick()
        assert b.d.sup.state == State.RUNNING
        assert b.d.drive_stale_ms == 30.0
        while b.n % 10 != 1:  # just after a status frame
            b.tick()
        b.drive = False
        last_status_ns = b.now
        ticks = 0
        while b.tick() == State.RUNNING:
            ticks += 1
            assert ticks < 100
        assert b.d.sup.fault == Fault.DRIVE_STALE
        # the fault on the first tick past the limit: within the limit plus one period of the last status
        assert (b.now - last_status_ns) / 1e6 == pytest.approx(31.0, abs=1.0)
        cmd = b.command()
        assert cmd["DC_Enable"] == 0 and cmd["DC_U"] == 0.0
        f = [e for e in b.events if e[2] == "fault"]
        assert f and f[0][3]["fault"] == "DRIVE_STALE"
    finally:
        b.close()


def test_with_the_frame_trigger_the_drive_age_counts_the_cells_ticks():
    """Lockstep over a slow transport: ten ticks between two statuses take 100 ms of wall time here, but the
    cell is the loop's clock, so the drive is 10 ticks old, not 100 ms (the timer loop would fault at 30 ms)."""
    b = DriveBench("drive-frame")
    try:
        for _ in range(30):
            b.tick()
        assert b.d.sup.state == State.RUNNING
        b.d.io.drive_age_tick_s = b.d.dt  # what Daemon.run sets with loop.trigger = frame
        period = PERIOD
        for _ in range(300):
            b.now += 9 * period  # each tick 10 ms after the last one (b.tick adds one period)
            assert b.tick() == State.RUNNING
        b.drive = False
        n = 0
        while b.tick() == State.RUNNING:
            b.now += 9 * period
            n += 1
        assert b.d.sup.fault == Fault.DRIVE_STALE and 20 <= n <= 31, n  # 30 ticks after the last status
    finally:
        b.close()


# ------------------------------------------------------------------------------------------ two processes
@pytest.mark.twoproc
def test_over_the_hub_a_silenced_drive_is_drive_stale_and_the_command_safe(tmp_path, record_property):
    from twoproc import HUB_STALE_MS, Probe, Rig, diagnose, finish, kill_spawned, pair
    from vvdyno_rt.bus.hub import CanHub

    hub = CanHub("drive", log_path=tmp_path / "hub.log", rt_priority=60)
    url = hub.start()
    rig = Rig("remote", url, stale_ms=HUB_STALE_MS)
    probe = Probe(rig)
    db = tmp_path / "run.sqlite"
    try:
        silent_s = 3.0
        pr = pair(tmp_path, ["emulate", *rig.sets(), *rig.bus_args(), "--cycle", "udds", "--json",
                             "--set", f"plant.faults.drive_status_silent_from_s={silent_s}"],
                  ["run", *rig.sets(), *rig.bus_args(), "--db", str(db), "--json", "--autostart"])
        assert probe.wait_state(int(State.RUNNING), 60), diagnose(tmp_path, probe)
        assert probe.wait_state(int(State.FAULT), 30), diagnose(tmp_path, probe)
        assert probe.fault_code() == int(Fault.DRIVE_STALE), diagnose(tmp_path, probe)
        time.sleep(0.3)
        cmds = probe.decoded("DynoCommand")
        assert cmds[-1][1]["DC_U"] == 0.0 and cmds[-1][1]["DC_Enable"] == 0
        statuses = probe.decoded("DynoStatus")
        rc, _ = finish(pr.daemon)
        finish(pr.emulator)
    finally:
        probe.close()
        kill_spawned()
        hub.stop()
    assert rc != 0  # the run ended in a latched fault (exit 3)
    f = [d for _, _, e, d in read_events(db) if e == "fault"][0]
    limit = f["limit_ms"]
    assert f["fault"] == "DRIVE_STALE" and limit == HUB_STALE_MS + 10.0
    # the probe's clock: from the last DynoStatus on the bus to the first safe DynoCommand after it
    t_last = statuses[-1][0]
    t_safe = next(t for t, c in cmds if t > t_last and c["DC_Enable"] == 0)
    gap_ms = (t_safe - t_last) * 1e3
    record_property("last_status_to_safe_command_ms", round(gap_ms, 1))
    print(f"last DynoStatus -> first safe DynoCommand: {gap_ms:.1f} ms (limit {limit} ms)")
    assert gap_ms <= limit + 10.0 + 20.0, gap_ms  # the limit, one status period, the hub's delivery slack


# ------------------------------------------------------------------------------------------ check
def test_check_states_the_limits_and_warns_for_a_drive_limit_under_two_cycles(capsys):
    import json

    from vvdyno_rt.cli import main

    assert main(["check", "--no-rt-probe", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["staleness"]["drive"] == {"limit_ms": 30.0, "cycle_ms": 10, "derived": True}
    assert out["staleness"]["cell"] == {"stale_ms": 5.0, "cycle_ms": {"TorqueCell": 1}}
    assert not any("DynoStatus" in w for w in out["warnings"])
    assert main(["check", "--no-rt-probe", "--json", "--set", "supervisor.drive_stale_ms=15"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert any("drive_stale_ms 15 ms is below two cycles of DynoStatus" in w for w in out["warnings"])
    assert out["protection"]["e2e"] == {"TorqueCell": True, "DynoStatus": True}
    assert "DynoStatus.DS_FaultBits bit 5: emergency stop" in out["protection"]["status_bits"]["drive"]
    assert main(["check", "--no-rt-probe", "--json", "--set", "can.e2e_exempt=[DynoStatus]",
                 "--set", "supervisor.unsafe_acknowledge=[e2e]"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["protection"]["e2e"]["DynoStatus"] is False
    assert any(w.startswith("DynoStatus (0x20) is received without E2E") for w in out["warnings"])
