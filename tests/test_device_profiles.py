"""Device profiles (config/devices/): a commercial-style torque flange (its own IDs, speed and torque in separate
frames, no E2E, kN.m, mounted the other way round, status flags by meaning) and a drive / valve controller (its own
command and status frames: a percent setpoint, an enable that is 2 when on, ΔP in kPa, flags and an error byte by
meaning). The codec maps each end to end (what the daemon sends and reads, what the emulator sends and reads), a bad
profile is exit 2 naming the field, and over the loopback hub the emulator speaks both profiles to a daemon
configured with them: the closed loop as with our own catalogue, the flange's fault bit CELL_IMPLAUSIBLE, the
valve's status silenced DRIVE_STALE with the safe command in the valve's own frame, its E-stop a fault naming it."""

from __future__ import annotations

import json
import signal
import time

import pytest

from vvdyno_rt.bus.codec import Codec
from vvdyno_rt.cli import main
from vvdyno_rt.config import load_config
from vvdyno_rt.flags import CELL_STATUS_BITS, DYNO_FAULT_BITS, Fault, State

FLANGE, VALVE = "config/devices/flange-t40.yaml", "config/devices/valve-d6.yaml"
PROFILES = (FLANGE, VALVE)
BIT = {n: b for b, n in DYNO_FAULT_BITS.items()}
CELL_BIT = {n: b for b, n in CELL_STATUS_BITS.items()}


@pytest.fixture(scope="module")
def codec() -> Codec:
    return Codec(load_config(["config/paper-rig.yaml", *PROFILES]).can)


def test_the_valve_takes_its_own_command_frame_and_our_u_in_percent(codec):
    m = codec.encode_dyno_command(0.5, True)
    d = codec.drive_command_message.decode(m.data, decode_choices=False)
    assert m.arbitration_id == 0x2A0 and d["VC_Setpoint"] == pytest.approx(50.0) and d["VC_Enable"] == 2
    back = codec.check(m).values
    assert back.u == pytest.approx(0.5) and back.enable
    safe = codec.drive_command_message.decode(codec.encode_dyno_command(0.0, False).data, decode_choices=False)
    assert safe["VC_Setpoint"] == 0.0 and safe["VC_Enable"] == 0
    # beyond the range: clamped to the signal's -100..100 %, not wrapped
    d = codec.drive_command_message.decode(codec.encode_dyno_command(-3.0, True).data, decode_choices=False)
    assert d["VC_Setpoint"] == pytest.approx(-100.0)


@pytest.mark.parametrize("meaning", [n for n in DYNO_FAULT_BITS.values() if n != "command conflict"])
def test_each_valve_status_condition_reaches_the_supervisor_by_meaning(codec, meaning):
    m = codec.encode_dyno_status(12.0e5, 0.25, BIT[meaning])
    d = codec.drive_status_message.decode(m.data, decode_choices=False)
    assert m.arbitration_id == 0x2A1 and d["VS_DeltaP"] == 1200 and d["VS_Position"] == pytest.approx(25.0)
    # the valve's own way of saying it: flags, active-low ones and bits of its error byte
    vendor = {"overpressure": d["VS_Errors"] == 1, "oil overtemperature": d["VS_Errors"] == 2,
              "drive fault": d["VS_Errors"] == 4, "command timeout": d["VS_Errors"] == 8,
              "not ready": d["VS_Ready"] == 0, "emergency stop": d["VS_EStop"] == 1,
              "interlock open": d["VS_InterlockClosed"] == 0}
    assert vendor[meaning] and sum(vendor.values()) == 1, (meaning, d)
    st = codec.check(m).values
    assert st.dp_pa == pytest.approx(12.0e5) and st.swash == pytest.approx(0.25) and st.fault_bits == BIT[meaning]
    ok = codec.check(codec.encode_dyno_status(0.0, 0.0, 0)).values
    assert ok.fault_bits == 0  # ready, interlock closed, no E-stop, no error


def test_a_condition_the_valve_does_not_report_is_not_invented(codec):
    # the valve has no command-conflict flag: the emulator's latch cannot be shown on its status (nor read back)
    assert codec.check(codec.encode_dyno_status(0.0, 0.0, BIT["command conflict"])).values.fault_bits == 0


def test_the_flange_sends_two_frames_of_its_own_signed_and_scaled_as_it_is_mounted(codec):
    w, t = 150.0, 210.5  # rad/s, N m
    frames = codec.encode_cell(w, t)
    assert [f.arbitration_id for f in frames] == [0x1A0, 0x1A1]
    msgs = {m.frame_id: m for m in codec.cell_messages}
    sp = msgs[0x1A0].decode(frames[0].data, decode_choices=False)
    tq = msgs[0x1A1].decode(frames[1].data, decode_choices=False)
    assert sp["FL_SpeedValue"] == pytest.approx(-w * 60 / (2 * 3.141592653589793), abs=1e-3)  # rpm, sign -1
    assert tq["FL_TorqueValue"] == pytest.approx(-t / 1000.0, abs=1e-5)  # kN m, sign -1
    assert sp["FL_SpeedValid"] == 1 and tq["FL_TorqueValid"] == 1 and tq["FL_Overload"] == 0 and tq["FL_Status"] == 0
    a, b = codec.check(frames[0]).values, codec.check(frames[1]).values
    assert a.speed_rad_s == pytest.approx(w, abs=1e-3) and a.status == 0
    assert b.torque_nm == pytest.approx(t, abs=0.011) and b.status == 0


@pytest.mark.parametrize("meaning", list(CELL_STATUS_BITS.values()))
def test_each_flange_condition_marks_its_frame_by_meaning(codec, meaning):
    frames = codec.encode_cell(10.0, 5.0, CELL_BIT[meaning])
    seen = [codec.check(f).values.status for f in frames]
    # speed invalid is the speed frame's flag, the others the torque frame's
    assert seen == ([CELL_BIT[meaning], 0] if meaning == "speed invalid" else [0, CELL_BIT[meaning]]), seen
    if meaning == "cell fault":  # both of the flange's fault bits mean it
        d = codec.cell_messages[1].decode(frames[1].data, decode_choices=False)
        assert d["FL_Status"] == 0b11


def test_check_lists_the_mapped_bits_and_warns_for_the_frames_without_e2e(capsys):
    assert main(["check", "-c", "config/paper-rig.yaml", "-c", FLANGE, "-c", VALVE, "--json"]) in (0, 1)
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    bits = out["protection"]["status_bits"]
    assert "VC_Status.VS_EStop: emergency stop" in bits["drive"]
    assert "VC_Status.VS_InterlockClosed = 0: interlock open" in bits["drive"]
    assert "FL_Torque.FL_Status bit 0: cell fault" in bits["cell"]
    assert out["protection"]["e2e"] == {"FL_Speed": False, "FL_Torque": False, "VC_Status": False}
    assert any("FL_Speed (0x1a0) is received without E2E" in w for w in out["warnings"])
    assert out["staleness"]["drive"]["cycle_ms"] == 10 and out["staleness"]["drive"]["limit_ms"] == 30


@pytest.mark.parametrize("sets, field", [
    (["can.drive.status.bits=[{means: exploded, bit: 0}]"], "can.drive.status.bits[0].means"),
    (["can.drive.status.bits=[{means: emergency stop, bit: 9}]"], "can.drive.status.bits[0].bit"),
    (["can.drive.command.u_signal=VC_Nothing"], "can.drive.command.u_signal"),
    (["can.drive.command.enable_on=0"], "can.drive.command"),
    (["can.drive.status.bits_signal=null", "can.drive.status.bits=null"], "can.drive.status"),
    (["can.signals.status.bits=[{means: overload, signal: FL_Nothing}]"], "can.signals.status.bits[0].signal"),
    (["can.signals.status.bits=[{means: emergency stop, signal: FL_Overload}]"], "can.signals.status.bits[0].means"),
])
def test_a_bad_profile_is_exit_2_naming_the_field(sets, field, capsys):
    argv = ["check", "-c", "config/paper-rig.yaml", "-c", FLANGE, "-c", VALVE]
    for s in sets:
        argv += ["--set", s]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert field in err and "Traceback" not in err, err


def test_a_relative_dbc_in_a_profile_is_the_profile_s_neighbour(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # not the repository: the DBC is found beside the YAML that names it
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    cfg = load_config([root / "config/paper-rig.yaml", root / VALVE])
    assert Path(cfg.can.drive.command.dbc) == root / "config/devices/valve-d6.dbc"


# ---------------------------------------------------------------------------------------- over the loopback hub
# (the two-process helpers of test_twoproc.py: the daemon and the emulator with the same layers)
from test_twoproc import _closed_loop_then_sigterm, _make_rig, start_pair  # noqa: E402
from twoproc import diagnose, finish, kill_spawned  # noqa: E402

RUNNING, FAULT = int(State.RUNNING), int(State.FAULT)


@pytest.fixture(autouse=True)
def _no_leftovers():
    yield
    kill_spawned()


@pytest.fixture
def hub_rig(request, tmp_path):
    yield from _make_rig("hub", request, tmp_path)


@pytest.mark.twoproc
def test_over_the_hub_the_shipped_profiles_close_the_loop_as_our_catalogue_does(hub_rig, tmp_path, record_property):
    """UDDS in lockstep, once on our catalogue and once on the flange and valve profiles: speed tracking and torque
    fidelity within 10 % of ours. Each run is taken relative to the offline sim of its own cycle segment (where a run
    starts on the cycle moves its figures by up to 18 % from run to run, measured on ours: 0.0480 and 0.0567 rpm)."""
    (tmp_path / "ours").mkdir()
    (tmp_path / "profiles").mkdir()
    m0, ref0 = _closed_loop_then_sigterm(hub_rig, tmp_path / "ours", lockstep=True, cycle="udds")
    m1, ref1 = _closed_loop_then_sigterm(hub_rig, tmp_path / "profiles", lockstep=True, both=PROFILES, cycle="udds")
    for k in ("speed_track_rms_rpm", "torque_err_true_lowpass_std_nm"):
        r0, r1 = m0[k] / ref0[k], m1[k] / ref1[k]
        print(f"{k}: profiles {m1[k]:.4f} (sim {ref1[k]:.4f}: x{r1:.3f}), our catalogue {m0[k]:.4f} "
              f"(sim {ref0[k]:.4f}: x{r0:.3f})")
        record_property(k, round(m1[k], 4))
        record_property("ours_" + k, round(m0[k], 4))
        assert abs(r1 - r0) <= 0.10 * r0, (k, m1[k], ref1[k], m0[k], ref0[k])


def _profile_run(rig, tmp_path, *plant_sets):
    sets = [a for s in plant_sets for a in ("--set", s)]
    return start_pair(rig, tmp_path, daemon_args=["--autostart"], emu_args=sets, cycle="udds", files=PROFILES)


def _first_fault(db) -> dict | None:
    from vvdyno_rt.telemetry.rundb import read_events

    return next((e[3] for e in read_events(db) if e[2] == "fault"), None)


@pytest.mark.twoproc
def test_over_the_hub_the_flange_s_fault_bit_is_cell_implausible(hub_rig, tmp_path):
    probe, emu, dmn, db, _ = _profile_run(hub_rig, tmp_path, "plant.faults.cell_status_bits=8",
                                          "plant.faults.cell_status_from_s=3.0")
    try:
        assert probe.wait_state(RUNNING, 60), diagnose(tmp_path, probe)
        assert probe.wait_state(FAULT, 30), diagnose(tmp_path, probe)
        assert probe.fault_code() == int(Fault.CELL_IMPLAUSIBLE), diagnose(tmp_path, probe)
        probe.ticks(20, 10)
        cmds = probe.commands()
        assert cmds[-1][1] == 0.0 and not cmds[-1][2], (cmds[-3:], diagnose(tmp_path, probe))  # the valve's frame, safe
        rc, summary = finish(dmn)
        finish(emu)
    finally:
        probe.close()
    assert summary["rx"]["cell_status_bad"] > 0, summary["rx"]
    ev = _first_fault(db)
    assert ev is not None and ev["fault"] == "CELL_IMPLAUSIBLE" and ev.get("reason") == "status", (ev, diagnose(tmp_path))


@pytest.mark.twoproc
def test_over_the_hub_the_valve_s_silence_is_drive_stale_and_its_e_stop_a_fault_naming_it(hub_rig, tmp_path):
    # the valve's status falls silent at 3 s: DRIVE_STALE within one status period (10 ms) plus the limit
    probe, emu, dmn, db, _ = _profile_run(hub_rig, tmp_path, "plant.faults.drive_status_silent_from_s=3.0")
    try:
        assert probe.wait_state(RUNNING, 60), diagnose(tmp_path, probe)
        assert probe.wait_state(FAULT, 30), diagnose(tmp_path, probe)
        assert probe.fault_code() == int(Fault.DRIVE_STALE), diagnose(tmp_path, probe)
        probe.ticks(20, 10)
        status = probe.codec.drive_status_message.frame_id
        with probe._lock:  # noqa: SLF001
            last_status = max(t for t, m in probe.frames if m.arbitration_id == status)
        t_safe = next(t for t, u, en in probe.commands() if t > last_status and u == 0.0 and not en)
        stale_ms = (t_safe - last_status) * 1e3
        print(f"valve status silent: last VC_Status -> first safe VC_Command {stale_ms:.1f} ms")
        finish(dmn)
        finish(emu)
    finally:
        probe.close()
    # the hub's limit is derived as for our DynoStatus (the valve's DBC cycle 10 ms): max(3 cycles, stale_ms + cycle)
    limit_ms = max(30.0, float(hub_rig.stale_ms) + 10.0)
    assert stale_ms <= limit_ms + 10.0 + 25.0, (stale_ms, limit_ms)  # + one status period + the hub's delivery
    assert _first_fault(db)["fault"] == "DRIVE_STALE", diagnose(tmp_path)

    # the valve's E-stop flag (SIGUSR2 presses it in the emulator): DYNO_FAULT naming it
    (tmp_path / "estop").mkdir()
    probe, emu, dmn, db, _ = _profile_run(hub_rig, tmp_path / "estop")
    try:
        assert probe.wait_state(RUNNING, 60), diagnose(tmp_path / "estop", probe)
        time.sleep(0.5)
        emu.send_signal(signal.SIGUSR2)
        assert probe.wait_state(FAULT, 30), diagnose(tmp_path / "estop", probe)
        assert probe.fault_code() == int(Fault.DYNO_FAULT), diagnose(tmp_path / "estop", probe)
        finish(dmn)
        finish(emu)
    finally:
        probe.close()
    ev = _first_fault(db)
    assert ev is not None and ev["fault"] == "DYNO_FAULT" and "emergency stop" in ev["names"], (ev, diagnose(tmp_path / "estop"))
