"""Tare (docs/supervisor.md#tare): at the first READY, shaft at rest and the dyno at the safe U, the torque cell's zero is
averaged over supervisor.tare_window_s before RUNNING may start, and the controller subtracts it. A moving shaft
skips it (event), an implausible zero is fault TARE (named, latched, a reset takes it again), tare: false waits
for nothing. Offline through the same Tick as the daemon; on UDDS a 0.5 N*m cell offset stops making the
virtual vehicle drift."""

import random

import pytest

from vvdyno_rt.offline import sim
from vvdyno_rt.config import Config, PlantConfig, SupervisorConfig
from vvdyno_rt.control.core import Controller
from vvdyno_rt.offline.replay import RecordedSupervisor
from vvdyno_rt.runtime.supervisor import Fault, State, Supervisor
from vvdyno_rt.runtime.tick import Reading, Tick

DT = 1e-3


def rig(offset_nm: float = 0.5, w: float = 0.0, sign: float = 1.0, configured: float = 0.0, **sup):
    cfg = Config()
    cfg.controller.sensors.torque_offset_nm = configured  # the controller and the supervisor read the same config
    sv = Supervisor(SupervisorConfig(autostart=True, **sup), DT, torque_sign=sign, torque_offset_nm=configured)
    ctl = Controller.from_config(cfg)
    tick = Tick(ctl, sv, 0.0)
    rng = random.Random(7)

    def reading() -> Reading:
        return Reading(w=w, t_meas=sign * (offset_nm + rng.gauss(0.0, 0.3)), dp=cfg.rig.dp_nominal_pa, enable=True)

    return sv, ctl, tick, reading


def run_ticks(tick, reading, n: int, t0: float = 0.0) -> tuple[list[State], float]:
    states, t = [], t0
    for _ in range(n):
        t += DT
        tick.update(t, reading())
        states.append(tick.state)
    return states, t


def test_at_rest_the_zero_is_taken_before_running_and_the_controller_subtracts_it():
    sv, ctl, tick, reading = rig(offset_nm=0.5)
    states, _ = run_ticks(tick, reading, 1200)
    first_running = states.index(State.RUNNING)
    # WAIT_SENSORS (10 fresh ticks), then READY for the 1 s window (1000 samples), then RUNNING
    assert 1000 <= first_running <= 1020 and all(s == State.READY for s in states[12:1000])
    ev = [e for e in sv.drain_events() if e[2] == "tare"]
    assert len(ev) == 1 and ev[0][1] == "info"
    d = ev[0][3]
    assert d["samples"] == 1000 and d["offset_nm"] == pytest.approx(0.5, abs=0.03)  # 0.3 / sqrt(1000) = 0.0095
    assert ctl.t_offset == pytest.approx(d["offset_nm"]) and sv.tare_offset_nm == ctl.t_offset
    assert sv.tare_summary()["status"] == "done"


def test_the_tare_follows_the_cell_sign():
    sv, ctl, tick, reading = rig(offset_nm=0.5, sign=-1.0)  # the cell reads inverted: raw = -(0.5 + noise)
    run_ticks(tick, reading, 1100)
    # T = sign * raw - t_offset: with the tared zero the corrected torque at rest is ~0
    assert ctl.t_offset == pytest.approx(0.5, abs=0.03)


def test_a_moving_shaft_skips_the_tare_with_a_warning_and_keeps_the_configured_offset():
    sv, ctl, tick, reading = rig(offset_nm=0.5, w=5.0, configured=0.2)  # 48 rpm
    states, _ = run_ticks(tick, reading, 50)
    assert states.index(State.RUNNING) < 20  # no wait
    ev = [e for e in sv.drain_events() if e[2] == "tare_skipped"]
    assert len(ev) == 1 and ev[0][1] == "warning" and "shaft moving at 47.75 rpm" in ev[0][3]["reason"]
    assert ctl.t_offset == 0.2 and sv.tare_offset_nm is None


def test_an_implausible_zero_is_fault_tare_and_a_reset_takes_it_again():
    sv, ctl, tick, reading = rig(offset_nm=8.0, tare_max_offset_nm=5.0)
    states, t = run_ticks(tick, reading, 1100)
    assert State.RUNNING not in states and sv.state == State.FAULT and sv.fault == Fault.TARE
    assert sv.command(0.3) == 0.0  # the safe U
    d = sv.fault_detail
    assert d["offset_nm"] == pytest.approx(8.0, abs=0.05) and d["max_offset_nm"] == 5.0
    assert any(e[2] == "fault" and e[3].get("offset_nm") for e in sv.drain_events())
    # the cell re-zeroed by the operator (offset 0.1 now): reset -> WAIT_SENSORS -> READY, tared again, RUNNING
    _, _, _, good = rig(offset_nm=0.1)
    tick.update(t + DT, Reading(w=0.0, t_meas=0.1, dp=0.0, enable=True, reset=True))
    states, _ = run_ticks(tick, good, 1100, t + DT)
    assert State.RUNNING in states and ctl.t_offset == pytest.approx(0.1, abs=0.03)


def test_tare_off_waits_for_nothing():
    sv, ctl, tick, reading = rig(offset_nm=0.5, tare=False)
    states, _ = run_ticks(tick, reading, 50)
    assert states.index(State.RUNNING) < 20 and ctl.t_offset == 0.0 and sv.tare_summary() == {"status": "off"}


def test_replay_applies_the_recorded_zero_at_the_start():
    ctl = Controller.from_config(Config())
    sup = RecordedSupervisor(0.0, tare_offset_nm=0.37)
    tick = Tick(ctl, sup, 0.0)
    sup.enabled = True
    tick.update(0.0, Reading(w=0.0, t_meas=0.4, dp=0.0))
    assert tick.running and ctl.t_offset == 0.37


def test_udds_with_a_cell_offset_tared_does_not_drift():
    """The issue's case on the first 300 s of UDDS x 0.65 from rest (plant.driver.min_speed_mps = 0): a 0.5 N*m
    cell offset the config does not know. Untared, the virtual vehicle sees 0.5 N*m of phantom torque."""
    pc = PlantConfig()
    pc.torque_cell.offset_nm = 0.5
    pc.driver.min_speed_mps = 0.0
    off = Config()
    off.supervisor.tare = False
    m_raw = sim.run(off, pc, duration_s=300.0).metrics
    m = sim.run(Config(), pc, duration_s=300.0).metrics
    assert m["tare"]["status"] == "done" and m["tare"]["offset_nm"] == pytest.approx(0.5, abs=0.03)
    assert m["road_fidelity_rms_rpm"] < 2.0 and abs(m["torque_err_true_mean_nm"]) < 0.05
    assert m_raw["road_fidelity_rms_rpm"] > 5.0 and m_raw["torque_err_true_mean_nm"] > 0.4
    assert m["final_state"] == "RUNNING"


def test_replay_reads_the_zero_from_the_run_and_survives_a_database_without_one(tmp_path):
    import sqlite3

    from vvdyno_rt.cli.replay import _tare_offset
    from vvdyno_rt.telemetry.rundb import RunDB

    db = tmp_path / "run.sqlite"
    with RunDB(db) as r:
        r.event(0.5, "info", "tare", {"offset_nm": 0.42, "samples": 1000})
    assert _tare_offset(str(db)) == 0.42
    with RunDB(tmp_path / "none.sqlite") as r:
        r.event(0.5, "warning", "tare_skipped", {"reason": "shaft moving"})
    assert _tare_offset(str(tmp_path / "none.sqlite")) is None
    bad = tmp_path / "bad.sqlite"
    sqlite3.connect(bad).close()  # no events table
    assert _tare_offset(str(bad)) is None
