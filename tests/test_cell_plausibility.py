"""Torque-cell plausibility (fault CELL_IMPLAUSIBLE): the review's items 4 and 5, reproduced and then refused.

4. counter-following spoofing: after every 40th genuine TorqueCell frame a forged one with the next counter and
   300 N*m; and one stale frame replayed every 20 ms.
5. TC_Status bits (speed invalid, torque invalid, overload) set: the frame is not a measurement.
Each is a counted event (RxState / rx stats) and, past supervisor.cell_implausible_limit, a fault.
"""

import math

import can
import pytest

from vvdyno_rt.bus.codec import Codec

from vvdyno_rt.bus.rx import RxState
from vvdyno_rt.bus.config import CanConfig
from vvdyno_rt.config import Config, SupervisorConfig
from vvdyno_rt.runtime.daemon import Daemon
from vvdyno_rt.runtime.supervisor import Fault, State, Supervisor, cell_step_limits

PERIOD = 1_000_000
FORGED_NM = 300.0


def _limits(cfg=None):
    cfg = cfg or Config()
    return cell_step_limits(cfg.supervisor, cfg.rig.j_shaft_kgm2, cfg.rig.k_nm_per_u, cfg.loop.dt_s)


def _genuine_torque(k):  # a cell's noise: no two consecutive samples alike
    return 10.0 + 0.3 * math.sin(0.7 * k) + 0.001 * (k % 7)


# ----------------------------------------------------------------------------- codec / RxState level


def test_counter_following_forgery_rejected_and_counted():
    tx, forger, rxc = Codec(), Codec(), Codec()
    st = RxState(rxc, _limits())
    used = []
    forged = 0
    for k in range(2001):  # the last forgery (k = 1999) is followed by a genuine frame too
        st(tx.encode_torque_cell(100.0, _genuine_torque(k)))
        if (c := st.take_cell()) is not None:
            used.append(c[1])
        if k % 40 == 39:
            forger._tx_tc.counter = tx._tx_tc.counter  # the genuine cell's next counter
            st(forger.encode_torque_cell(100.0, FORGED_NM))
            forged += 1
            if (c := st.take_cell()) is not None:
                used.append(c[1])
    stats = rxc.checkers["TorqueCell"].stats
    assert forged == 50
    assert max(used) < 11.0  # no forged value was ever a measurement
    assert st.cell_step_bad == forged and stats.cell_step_bad == forged
    # the genuine frame after each forgery carries the same counter with other contents: a counter conflict
    assert stats.second_sender == forged and stats.repeated_counter == 0
    assert st.cell_sequence_errors() == forged
    assert rxc.rx_stats().as_dict()["cell_step_bad"] == forged


def test_repeated_identical_frame_is_a_repetition_not_a_second_sender():
    tx, rxc = Codec(), Codec()
    f = [tx.encode_torque_cell(1.0, 2.0) for _ in range(3)]
    assert rxc.check(f[0]) and rxc.check(f[1])
    assert rxc.check(f[1]) is None
    st = rxc.checkers["TorqueCell"].stats
    assert st.repeated_counter == 1 and st.second_sender == 0


def test_frame_after_a_counter_gap_is_not_used_until_the_sequence_continues():
    tx, rxc = Codec(), Codec()
    st = RxState(rxc, _limits())
    f = [tx.encode_torque_cell(1.0, float(i)) for i in range(6)]
    st(f[0])
    assert st.take_cell()[1] == pytest.approx(0.0)
    st(f[2])  # one lost: accepted by E2E (lost_frames), not a measurement
    assert st.take_cell() is None and st.cell_gap_dropped == 1
    st(f[3])
    assert st.take_cell()[1] == pytest.approx(3.0)
    stats = rxc.checkers["TorqueCell"].stats
    assert stats.lost_frames == 1 and stats.cell_gap_dropped == 1 and stats.rejected == 0


def test_status_bits_frame_not_used_and_counted():
    tx, rxc = Codec(), Codec()
    st = RxState(rxc)
    st(tx.encode_torque_cell(10.0, 5.0))
    assert st.take_cell()[1] == pytest.approx(5.0)
    st(tx.encode_torque_cell(10.0, 900.0, status=0x7))
    assert st.take_cell() is None and st.cell == pytest.approx((10.0, 5.0), abs=1e-3)
    assert st.cell_status_bad == 1 and st.cell_status_bits == 0x7
    assert rxc.rx_stats().cell_status_bad == 1
    st(tx.encode_torque_cell(10.0, 6.0))
    assert st.take_cell()[1] == pytest.approx(6.0)


def test_step_limit_defaults():
    dw, dtq, mw, mtq, period = _limits()
    cfg = Config()
    # derived from the rig: (torque_limit + K) / J_shaft, doubled
    assert dw == pytest.approx(2.0 * (cfg.supervisor.torque_limit_nm + cfg.rig.k_nm_per_u) / cfg.rig.j_shaft_kgm2)
    one = dtq * period + mtq
    assert 100.0 < one < 150.0  # verify's near-ideal steps (<= ~100 N*m) pass, ~150 N*m in 1 ms does not

    def step(d_nm):
        tx, rxc = Codec(), Codec()
        st = RxState(rxc, _limits())
        st(tx.encode_torque_cell(50.0, 0.0))
        st(tx.encode_torque_cell(50.0, d_nm))
        return st.cell_step_bad

    assert step(100.0) == 0 and step(-100.0) == 0
    assert step(150.0) == 1 and step(-150.0) == 1
    # a rejected step is accepted once enough time has passed for it (the bound grows with the time since)
    tx, rxc = Codec(), Codec()
    st = RxState(rxc, _limits())
    st(tx.encode_torque_cell(50.0, 0.0))
    for _ in range(3):
        st(tx.encode_torque_cell(50.0, 300.0))
    assert st.cell_step_bad == 2 and st.cell[1] == pytest.approx(300.0)


def test_plant_emulator_cell_never_implausible():
    """The paper rig's emulated cell (0.3 N*m noise, 0.05 N*m resolution, 95 N*m powertrain, 0.1 s lag) and
    verify's near-ideal step (time constant 1e-6 s) of the largest torque the dyno can follow."""
    from vvdyno_rt.config import PlantConfig
    from vvdyno_rt.plant.model import Plant
    from vvdyno_rt.offline.sim import ProfileDriver
    from vvdyno_rt.procedures.runner import Profile

    cfg = Config()
    for tau, profile in ((0.1, None), (1e-6, Profile("step", 20.0, step=100.0, t_on=0.5, t_off=1.0))):
        pc = PlantConfig()
        pc.powertrain.time_constant_s = tau
        pc.powertrain.torque_limit_nm = 200.0 if profile else 95.0
        plant = Plant(pc, cfg.vehicle, cfg.loop.dt_s, None)
        if profile is not None:
            plant.driver = ProfileDriver(profile, plant.driver)
        tx, rxc = Codec(), Codec()
        st = RxState(rxc, _limits(cfg))
        t_prev, big = None, 0.0
        for k in range(1500):
            plant.step(0.3 * math.sin(k * 0.01))
            w, t, _ = plant.measure()
            st(tx.encode_torque_cell(w, t))
            if t_prev is not None:
                big = max(big, abs(t - t_prev))
            t_prev = t
        assert st.cell_step_bad == 0 and st.cell_status_bad == 0, (tau, big)
        if profile is not None:
            assert big > 90.0  # the step did show at the cell


# ----------------------------------------------------------------------------- supervisor


def test_supervisor_cell_buckets():
    cfg = SupervisorConfig(autostart=True)
    sup = Supervisor(cfg, 1e-3)
    t = 0.0
    for _ in range(20):
        t += 1e-3
        sup.update(t, sensor_age_s=0.0, w=1.0, t_meas=1.0)
    assert sup.state == State.RUNNING
    # 5 step-bad frames in a burst: at the limit, no fault; the 6th trips
    n = 0
    for _ in range(5):
        t += 1e-3
        n += 1
        sup.update(t, sensor_age_s=0.0, w=1.0, t_meas=1.0, cell_step_bad=n)
    assert sup.state == State.RUNNING
    t += 1e-3
    sup.update(t, sensor_age_s=0.0, w=1.0, t_meas=1.0, cell_step_bad=n + 1)
    assert sup.state == State.FAULT and sup.fault == Fault.CELL_IMPLAUSIBLE
    assert sup.fault_detail["reason"] == "step"


def test_supervisor_status_frames_that_leave_the_cell_stale_are_implausible_not_stale():
    sup = Supervisor(SupervisorConfig(autostart=True), 1e-3)
    t = 0.0
    for _ in range(20):
        t += 1e-3
        sup.update(t, sensor_age_s=0.0, w=1.0, t_meas=1.0)
    n, age = 0, 0.0
    while sup.state == State.RUNNING:
        t += 1e-3
        n += 1
        age += 1e-3
        sup.update(t, sensor_age_s=age, w=1.0, t_meas=1.0, cell_status_bad=n, cell_status_bits=0x7)
    assert sup.fault == Fault.CELL_IMPLAUSIBLE and sup.fault_detail["reason"] == "status"
    assert sup.fault_detail["bits"] == 0x7 and n <= 6
    # a silent cell is still STALE_SENSOR
    sup = Supervisor(SupervisorConfig(autostart=True), 1e-3)
    for _ in range(20):
        t += 1e-3
        sup.update(t, sensor_age_s=0.0, w=1.0, t_meas=1.0)
    sup.update(t + 0.01, sensor_age_s=0.01, w=1.0, t_meas=1.0)
    assert sup.fault == Fault.STALE_SENSOR


def test_config_cell_limits_protective_bounds():
    with pytest.raises(ValueError, match="cell_torque_slew_nm_per_ms"):
        SupervisorConfig(cell_torque_slew_nm_per_ms=5000.0)
    with pytest.raises(ValueError, match="cell_implausible_limit"):
        SupervisorConfig(cell_implausible_limit=5000)
    SupervisorConfig(cell_torque_slew_nm_per_ms=5000.0, unsafe_acknowledge=["cell_torque_slew_nm_per_ms"])
    with pytest.raises(ValueError):
        SupervisorConfig(cell_accel_factor=0.5)


# ----------------------------------------------------------------------------- through Daemon.tick


class _Rig:
    """A Daemon on a python-can virtual bus, ticked with an injected clock; the test sends the cell's frames."""

    def __init__(self, channel):
        # the virtual bus stamps frames with the wall clock, and the ticks run faster: no rate check
        self.cfg = Config(can=CanConfig(interface="virtual", channel=channel, rate_check_factor=None))
        self.feeder = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        self.bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        self.enc, self.forger = Codec(self.cfg.can), Codec(self.cfg.can)
        self.d = Daemon(self.cfg, self.bus, Codec(self.cfg.can), autostart=True)
        self.d._measure_compute = False
        self.now = 1_000_000_000
        self.d.start(self.now)
        self.k = 0
        self.t_meas = []

    def send(self, m):
        self.feeder.send(m)

    def cell(self, torque, status=0):
        self.send(self.enc.encode_torque_cell(50.0, torque, status))

    def tick(self):
        if self.k % 10 == 0:
            self.send(self.enc.encode_dyno_status(1.45e7, 0.0, 0))
        self.k += 1
        while self.feeder.recv(0) is not None:
            pass
        self.now += PERIOD
        s = self.d.tick(self.now)
        self.t_meas.append(self.d.reading.t_meas)  # the cell torque this tick ran on
        return s

    def close(self):
        self.feeder.shutdown()
        self.bus.shutdown()


def test_daemon_counter_following_forgery_faults_cell_implausible():
    r = _Rig("cell-forgery")
    try:
        for k in range(100):
            r.cell(_genuine_torque(k))
            assert r.tick() != State.FAULT
        assert r.d.sup.state == State.RUNNING
        forged = ticks = 0
        k = 100
        while r.d.sup.state == State.RUNNING and ticks < 4000:
            r.cell(_genuine_torque(k))
            if k % 40 == 39:
                r.forger._tx_tc.counter = r.enc._tx_tc.counter
                r.send(r.forger.encode_torque_cell(50.0, FORGED_NM))
                forged += 1
            r.tick()
            ticks += 1
            k += 1
        sup = r.d.sup
        print(f"forged {forged} frames, fault after {ticks} ms: {sup.fault.name} {sup.fault_detail}")
        assert sup.fault == Fault.CELL_IMPLAUSIBLE and sup.fault_detail["reason"] == "step"
        assert forged <= 8 and ticks <= 320
        assert max(r.t_meas) < 11.0  # never a forged value in the loop
        assert r.d.rx.cell_step_bad == forged
        assert r.d.summary()["rx"]["cell_step_bad"] == forged
    finally:
        r.close()


def test_daemon_stale_frame_replayed_every_20ms_not_used_and_faults():
    r = _Rig("cell-replay")
    try:
        stale = None
        for k in range(100):
            m = r.enc.encode_torque_cell(50.0, _genuine_torque(k))
            if k == 50:
                stale = m
                stale_t = _genuine_torque(k)
            r.send(m)
            r.tick()
        assert r.d.sup.state == State.RUNNING
        used = replays = ticks = 0
        k = 100
        while r.d.sup.state == State.RUNNING and ticks < 4000:
            r.cell(_genuine_torque(k))
            if k % 20 == 0:
                r.send(can.Message(arbitration_id=stale.arbitration_id, data=bytes(stale.data), is_extended_id=False))
                replays += 1
            r.tick()
            used += r.t_meas[-1] == pytest.approx(stale_t, abs=5e-4) and r.t_meas[-2] != r.t_meas[-1]
            ticks += 1
            k += 1
        sup = r.d.sup
        print(f"{replays} replays, used on {used} ticks, fault after {ticks} ms: {sup.fault.name} {sup.fault_detail}")
        assert sup.fault == Fault.CELL_IMPLAUSIBLE and sup.fault_detail["reason"] == "sequence"
        assert replays <= 8 and used <= 1
    finally:
        r.close()


def test_daemon_status_bits_frames_not_used_and_fault():
    r = _Rig("cell-status")
    try:
        for k in range(100):
            r.cell(_genuine_torque(k))
            r.tick()
        assert r.d.sup.state == State.RUNNING
        bad = ticks = 0
        k = 100
        while r.d.sup.state == State.RUNNING and ticks < 4000:
            if k % 24 == 0:  # 165 of 3971 in the review: one in 24
                r.cell(500.0, status=0x7)
                bad += 1
            else:
                r.cell(_genuine_torque(k))
            r.tick()
            ticks += 1
            k += 1
        sup = r.d.sup
        print(f"{bad} status frames, fault after {ticks} ms: {sup.fault.name} {sup.fault_detail}")
        assert sup.fault == Fault.CELL_IMPLAUSIBLE and sup.fault_detail["reason"] == "status"
        assert sup.fault_detail["bits"] == 0x7
        assert max(r.t_meas) < 11.0
        assert r.d.summary()["rx"]["cell_status_bad"] == bad
    finally:
        r.close()
