"""vvdyno-rt monitor: the aggregation on synthetic frames, the listen-only bus, and the command against a running
emulator + daemon pair on the loopback relay (the demo's transport)."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import can
import pytest

from twoproc import Probe, Rig, control_key_file, diagnose, finish, kill_spawned, pair, HUB_STALE_MS
from vvdyno_rt.bus.codec import Codec
from vvdyno_rt.bus.config import CanConfig
from vvdyno_rt.runtime.monitor import ListenOnlyBus, Monitor, sparkline
from vvdyno_rt.runtime.supervisor import State

RUNNING = int(State.RUNNING)


@pytest.fixture(autouse=True)
def _no_leftovers():
    yield
    kill_spawned()


def _feed_cell_second(mon: Monitor, tx: Codec, t0: float, *, rpm: float = 600.0, nm: float = 20.0, state: int = RUNNING,
                      fault: int = 0, skip_cmd_ms=()) -> float:
    """One second of a healthy bus at its DBC rates (1 ms cell + command, 10 ms statuses), times from t0."""
    t = t0
    for k in range(1000):
        t = t0 + k * 1e-3
        mon.feed(tx.encode_torque_cell(rpm * 3.141592653589793 / 30, nm), t)
        if k not in skip_cmd_ms:
            mon.feed(tx.encode_dyno_command(0.25, True), t + 1e-4)
        if k % 10 == 0:
            mon.feed(tx.encode_dyno_status(2100 * 6894.757, 0.2, 0), t + 2e-4)
            mon.feed(tx.encode_controller_status((rpm + 1.0) * 3.141592653589793 / 30, 21.0, state, fault), t + 3e-4)
    return t


def test_values_rates_and_e2e_from_frames():
    tx = Codec(CanConfig())
    mon = Monitor(Codec(CanConfig()), window_s=1.0, t0=0.0)
    t = _feed_cell_second(mon, tx, 0.0, skip_cmd_ms=range(500, 505))  # five commands missing: one 6 ms gap
    snap = mon.snapshot(t + 1e-3)
    assert snap["controller"]["state"] == "RUNNING" and snap["controller"]["fault"] == "NONE"
    v = snap["values"]
    assert v["w_rpm"] == pytest.approx(600.0, abs=0.01) and v["w_v_rpm"] == pytest.approx(601.0, abs=0.01)
    assert v["speed_error_rpm"] == pytest.approx(-1.0, abs=0.02)
    assert v["t_meas_nm"] == pytest.approx(20.0, abs=0.001) and v["u"] == pytest.approx(0.25, abs=1e-4)
    assert v["enable"] is True and v["dp_psi"] == pytest.approx(2100.0, abs=0.5)
    m = snap["messages"]
    assert m["TorqueCell"]["rate_hz"] == pytest.approx(1000.0, rel=0.01) and m["TorqueCell"]["expected_hz"] == 1000.0
    assert m["DynoStatus"]["rate_hz"] == pytest.approx(100.0, rel=0.02) and m["DynoStatus"]["rate_status"] == "ok"
    assert m["ControlRequest"]["rate_status"] == "event"
    assert snap["e2e_errors"] == 0
    assert snap["command_gaps"]["count"] == 1  # the 6 ms hole (>= 3 periods); the 1 ms spacing is not a gap
    assert m["DynoCommand"]["max_gap_ms"] == pytest.approx(6.0, abs=0.01)
    # a frame with a broken CRC, one on an unknown ID, the same frame twice: each counted where it belongs
    bad = tx.encode_torque_cell(0.0, 0.0)
    bad.data[0] ^= 0xFF
    mon.feed(bad, t + 0.002)
    mon.feed(can.Message(arbitration_id=0x123, data=bytes(8), is_extended_id=False), t + 0.003)
    again = tx.encode_dyno_status(1e7, 0.0, 0)
    mon.feed(again, t + 0.004)
    mon.feed(again, t + 0.005)
    snap = mon.snapshot(t + 0.006)
    assert snap["messages"]["TorqueCell"]["e2e"]["bad_crc"] == 1
    assert snap["messages"]["DynoStatus"]["e2e"]["repeated_counter"] == 1
    assert snap["unknown_frames"] == 1 and snap["e2e_errors"] == 2
    assert snap["messages"]["TorqueCell"]["e2e_status"] == "errors"


def test_missing_message_state_change_and_fault():
    tx = Codec(CanConfig())
    mon = Monitor(Codec(CanConfig()), window_s=1.0)
    t = _feed_cell_second(mon, tx, 0.0)
    # the daemon faults: ControllerStatus says FAULT OVERSPEED (code 3) while the cell goes quiet
    mon.feed(tx.encode_controller_status(0.0, 0.0, int(State.FAULT), 3), t + 0.01)
    snap = mon.snapshot(t + 2.5)
    c = snap["controller"]
    assert c["state"] == "FAULT" and c["fault"] == "OVERSPEED" and c["fault_code"] == 3
    assert [(x["from"], x["to"]) for x in c["transitions"]] == [(None, "RUNNING"), ("RUNNING", "FAULT")]
    assert snap["messages"]["TorqueCell"]["rate_status"] == "missing"  # nothing in the last window
    assert snap["messages"]["TorqueCell"]["rate_hz"] == 0.0


def test_sparkline():
    assert sparkline([0, 1, 2, 3, 4, 5, 6, 7], 8) == "▁▂▃▄▅▆▇█"
    assert sparkline([float("nan"), 1.0, 1.0], 3) == " ▄▄"
    assert sparkline(list(range(100)), 10) == sparkline(list(range(90, 100)), 10)  # the newest `width`
    assert sparkline([], 5) == ""


def test_the_monitor_bus_cannot_send():
    raw = can.Bus(interface="virtual", channel="mon-test", ignore_config=True)
    other = can.Bus(interface="virtual", channel="mon-test", ignore_config=True)
    try:
        lo = ListenOnlyBus(raw)
        with pytest.raises(PermissionError, match="listen-only"):
            lo.send(can.Message(arbitration_id=0x11, data=bytes(8)))
        assert other.recv(0.05) is None  # nothing reached the bus
        other.send(can.Message(arbitration_id=0x10, data=bytes(8)))
        assert lo.recv(1.0).arbitration_id == 0x10  # it does receive
    finally:
        other.shutdown()
        raw.shutdown()


def _monitor(*argv: str, timeout: float = 30.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "vvdyno_rt", "monitor", *argv], capture_output=True, text=True,
                          timeout=timeout)


def test_monitor_refuses_an_in_process_bus_and_says_when_the_bus_is_silent(tmp_path):
    r = _monitor("--once", "--interface", "virtual", "--channel", "x")
    assert r.returncode == 2 and "--interface virtual" in r.stderr
    from vvdyno_rt.bus.hub import CanHub

    hub = CanHub("mon-silent", log_path=tmp_path / "hub.log")
    url = hub.start()
    try:
        r = _monitor("--once", "--json", "--interface", "remote", "--channel", url, "--timeout", "0.5")
    finally:
        hub.stop()
    assert r.returncode == 1, r.stderr
    assert f"no frame on remote:{url}" in r.stderr
    snap = json.loads(r.stdout)
    assert snap["frames"] == 0 and snap["controller"]["state"] is None
    assert snap["messages"]["TorqueCell"]["rate_status"] == "missing"


@pytest.mark.twoproc
def test_monitor_once_json_against_a_running_pair_and_sends_nothing(tmp_path):
    """The emulator and the daemon as processes on the loopback relay (what `demo` runs); the monitor's snapshot
    has the state and live values; a third client that records every frame on the relay sees nothing from it."""
    from vvdyno_rt.bus.hub import CanHub

    hub = CanHub("mon-pair", log_path=tmp_path / "hub.log", rt_priority=60)
    url = hub.start()
    rig = Rig("remote", url, stale_ms=HUB_STALE_MS, key_file=control_key_file(tmp_path),
              extra=["supervisor.max_stall_periods=200"])
    probe = Probe(rig)
    try:
        db = tmp_path / "run.sqlite"
        pr = pair(tmp_path, ["emulate", *rig.sets(), *rig.bus_args(), "--cycle", "udds", "--json"],
                  ["run", *rig.sets(), *rig.bus_args(), "--autostart", "--db", str(db), "--json"])
        emu, dmn = pr.emulator, pr.daemon
        assert probe.wait_state(RUNNING, 60), diagnose(tmp_path, probe)
        n_before = len(probe.frames)
        r = _monitor("--once", "--json", "--interface", "remote", "--channel", url, "--window", "1", "--db", str(db), "--set",
                     f"can.control_key_file={rig.key_file}")
        assert r.returncode == 0, r.stderr
        snap = json.loads(r.stdout)
        time.sleep(0.3)
        with probe._lock:
            seen = [m for _, m in probe.frames[n_before:]]
        d_rc, summary = finish(dmn)
        finish(emu)
    finally:
        probe.close()
        hub.stop()
    c, v, m = snap["controller"], snap["values"], snap["messages"]
    assert c["state"] == "RUNNING" and c["fault"] == "NONE", snap
    assert c["status_age_s"] < 1.0  # the state is live, not the first frame of the window
    for key in ("w_rpm", "w_v_rpm", "t_meas_nm", "u", "dp_bar"):
        assert v[key] is not None, (key, v)
    assert v["enable"] is True and 1000 < v["dp_psi"] < 3000  # the emulator's dP band is 2000-2200 psi
    assert abs(v["w_rpm"] - v["w_v_rpm"]) < 50  # the closed loop tracks
    for name in ("TorqueCell", "DynoCommand", "DynoStatus", "ControllerStatus"):
        assert m[name]["frames"] > 0 and m[name]["rate_hz"] > 0, (name, m[name])
        assert m[name]["e2e"]["bad_crc"] == 0 and m[name]["e2e"]["bad_dlc"] == 0, (name, m[name])
    assert m["TorqueCell"]["expected_hz"] == 1000.0 and m["DynoStatus"]["expected_hz"] == 100.0
    assert snap["unknown_frames"] == 0 and snap["bus"] == f"remote:{url}"
    # listen-only: every frame on the relay while the monitor ran came from the emulator or the daemon -- known
    # IDs, no ControlRequest (autostart; the probe sends none), each ID a single E2E sequence (a copy or a second
    # sender would be a repeated counter / second_sender)
    chk = Codec(rig.can_config())
    ids = {chk.messages[n].frame_id for n in ("TorqueCell", "DynoCommand", "DynoStatus", "ControllerStatus")}
    assert seen and {x.arbitration_id for x in seen} <= ids
    for x in seen:
        chk.check(x)
    st = chk.rx_stats()
    assert st.repeated_counter == 0 and st.second_sender == 0 and st.unknown_id == 0 and st.bad_crc == 0, st
    assert d_rc == 0 and summary["fault"] == "NONE", (summary, diagnose(tmp_path))
    assert summary["rx"]["unknown_id"] == 0 and summary["rx"]["second_sender"] == 0
    # the daemon's overruns, read from its live run database (the bus does not carry them): a count so far
    dd = snap["daemon"]
    assert dd["error"] is None and 0 < dd["ticks"] <= summary["ticks"], dd
    assert 0 <= dd["overruns"] <= summary["overruns"] and dd["samples"] <= dd["ticks"]
