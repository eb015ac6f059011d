"""`vvdyno-rt operate` against a running emulator and daemon over the loopback hub: the operator's enable (kept
alive while the command runs, expiring when it is killed), status, disable, a wrong key refused and counted, and a
reset refused while the emergency stop is still pressed, accepted once it is released."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time

import pytest

from twoproc import HUB_STALE_MS, Probe, Rig, control_key_file, diagnose, finish, kill_spawned, pair
from vvdyno_rt.bus.config import write_control_key
from vvdyno_rt.flags import Fault, State
from vvdyno_rt.telemetry.rundb import read_events

pytestmark = pytest.mark.twoproc

READY, RUNNING, FAULT = int(State.READY), int(State.RUNNING), int(State.FAULT)


@pytest.fixture
def hub(tmp_path):
    from vvdyno_rt.bus.hub import CanHub

    h = CanHub("operate", log_path=tmp_path / "hub.log", rt_priority=60)
    url = h.start()
    yield url
    kill_spawned()
    h.stop()


def operate(rig: Rig, *argv: str, key=None, timeout: float = 60.0) -> subprocess.CompletedProcess:
    key_args = ["--key-file", str(key)] if key is not None else []
    return subprocess.run([sys.executable, "-m", "vvdyno_rt", "operate", *argv, *rig.sets(), *rig.bus_args(),
                           *key_args, "--json"], capture_output=True, text=True, timeout=timeout)


def start(rig: Rig, tmp_path, *emu_sets: str, daemon_sets: tuple[str, ...] = ()):
    db = tmp_path / "run.sqlite"
    pr = pair(tmp_path, ["emulate", *rig.sets(), *rig.bus_args(), "--cycle", "udds", "--json", *emu_sets],
              ["run", *rig.sets(), *rig.bus_args(), "--db", str(db), "--json", *daemon_sets])
    return pr, db


def test_enable_runs_killed_it_expires_and_a_wrong_key_is_refused_and_counted(hub, tmp_path, record_property):
    rig = Rig("remote", hub, stale_ms=HUB_STALE_MS, key_file=control_key_file(tmp_path))
    probe = Probe(rig)
    pr, db = start(rig, tmp_path)
    try:
        assert probe.wait_state(READY, 60), diagnose(tmp_path, probe)
        st = operate(rig, "status")
        assert st.returncode == 0, st.stderr
        assert json.loads(st.stdout.splitlines()[-1])["state"] == "READY"
        # a wrong key: refused by the daemon (counted), operate gives up after its timeout
        wrong = tmp_path / "wrong.key"
        write_control_key(wrong)
        bad = operate(rig, "enable", "--timeout", "1.5", key=wrong)
        assert bad.returncode == 1 and "no RUNNING" in bad.stderr, (bad.stdout, bad.stderr)
        assert probe.controller_state() == READY
        # the right key: RUNNING while operate runs
        op = subprocess.Popen([sys.executable, "-m", "vvdyno_rt", "operate", "enable", *rig.sets(), *rig.bus_args(),
                               "--operator", "alice", "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True)
        lines: list[dict] = []
        reader = threading.Thread(target=lambda: lines.extend(json.loads(x) for x in op.stdout if x.strip()),
                                  daemon=True)
        reader.start()
        try:
            assert probe.wait_state(RUNNING, 30), diagnose(tmp_path, probe)
            # operate reports what it sees on the bus: RUNNING, in its own output, before it is killed (it samples
            # the daemon's ControllerStatus once a refresh, and a loaded machine may start it late)
            t_end = time.monotonic() + 30
            while not any(x.get("state") == "RUNNING" for x in list(lines)) and time.monotonic() < t_end:
                time.sleep(0.05)
            assert any(x.get("state") == "RUNNING" for x in list(lines)), lines
            time.sleep(1.0)
            assert probe.controller_state() == RUNNING  # kept alive past enable_timeout_ms (500 ms)
            t_kill = time.monotonic()
            op.kill()  # no stop request: the enable has to expire in the daemon
            op.wait(10)
        finally:
            if op.poll() is None:
                op.kill()
        assert probe.wait_state(READY, 5), diagnose(tmp_path, probe)
        cmds = probe.decoded("DynoCommand")
        t_safe = next(t for t, c in cmds if t > t_kill and c["DC_Enable"] == 0)
        expiry_ms = (t_safe - t_kill) * 1e3
        record_property("kill_to_safe_command_ms", round(expiry_ms, 1))
        print(f"operate killed -> first safe DynoCommand: {expiry_ms:.0f} ms (enable_timeout_ms 500)")
        # the last refresh came up to one refresh period (125 ms) before the kill; the enable lasts 500 ms after it
        assert 500 - 125 - 50 <= expiry_ms <= 500 + 100, expiry_ms
        reader.join(10)
        assert lines and all(x["operator"] == "alice" for x in lines)
        # disable: a no-op from READY, then status still READY
        dis = operate(rig, "disable")
        assert dis.returncode == 0 and json.loads(dis.stdout.splitlines()[-1])["state"] == "READY", dis.stderr
        rc, summary = finish(pr.daemon)
        finish(pr.emulator)
    finally:
        probe.close()
    assert rc == 0 and summary["rx"]["auth_failed"] >= 3, summary["rx"]  # the wrong key's requests, each counted
    ev = [(e[2], e[3]) for e in read_events(db)]
    assert any(e == "control_refused" for e, _ in ev)
    assert any(e == "enable_expired" for e, _ in ev)


def test_reset_is_refused_while_the_emergency_stop_is_pressed_and_accepted_once_released(hub, tmp_path):
    rig = Rig("remote", hub, stale_ms=HUB_STALE_MS, key_file=control_key_file(tmp_path))
    probe = Probe(rig)
    # the emulator's driver keeps the shaft turning, so the reset's speed rule is lifted here (test_supervisor.py)
    pr, db = start(rig, tmp_path, daemon_sets=("--autostart", "--set", "supervisor.reset_max_speed_rpm=12000",
                                               "--set", "supervisor.unsafe_acknowledge=[reset_max_speed_rpm]"))
    try:
        assert probe.wait_state(RUNNING, 60), diagnose(tmp_path, probe)
        pr.emulator.send_signal(signal.SIGUSR2)  # the E-stop pressed (DS_FaultBits bit 5)
        assert probe.wait_state(FAULT, 10), diagnose(tmp_path, probe)
        assert probe.fault_code() == int(Fault.DYNO_FAULT)
        refused = operate(rig, "reset")
        assert refused.returncode == 1 and "refused" in refused.stderr and "DYNO_FAULT" in refused.stderr, (
            refused.stdout, refused.stderr, diagnose(tmp_path, probe))
        assert probe.controller_state() == FAULT
        pr.emulator.send_signal(signal.SIGUSR2)  # released
        deadline = time.monotonic() + 10
        while probe.decoded("DynoStatus")[-1][1]["DS_FaultBits"] & 32 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert probe.controller_state() == FAULT  # latched: releasing the E-stop does not restart anything
        ok = operate(rig, "reset")
        assert ok.returncode == 0, (ok.stdout, ok.stderr, diagnose(tmp_path, probe))
        assert json.loads(ok.stdout.splitlines()[-1])["fault"] == "DYNO_FAULT"
        assert probe.wait_state(RUNNING, 10), diagnose(tmp_path, probe)  # autostart: back to RUNNING
        finish(pr.daemon)
        finish(pr.emulator)
    finally:
        probe.close()
    ev = [(e[2], e[3]) for e in read_events(db)]
    fault = next(d for e, d in ev if e == "fault")
    assert fault["fault"] == "DYNO_FAULT" and fault["names"] == ["emergency stop"]
    why = next(d for e, d in ev if e == "reset_refused")
    assert "emergency stop" in why["reason"]
    assert any(e == "reset" for e, _ in ev)


def test_without_a_key_or_a_daemon_it_says_so(tmp_path, hub):
    rig = Rig("remote", hub, stale_ms=HUB_STALE_MS)
    r = operate(rig, "enable")
    assert r.returncode == 2 and "--key-file" in r.stderr
    r = operate(rig, "status", "--timeout", "0.5")
    assert r.returncode == 1 and "no ControllerStatus" in r.stderr
