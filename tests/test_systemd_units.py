"""The shipped units under real systemd: systemd 252 booted as PID 1 in the QEMU guest (tests/harness), the
units installed as docs/loop.md says (unchanged: /opt/vvdyno-rt/bin/vvdyno-rt is a link to this checkout's
console script), a bench config in /etc/vvdyno-rt/ (vcan0, the guest's 100 Hz tuning, autostart), and the
emulator standing in for the rig. Each test is one behaviour of the units themselves:

  - vvdyno-vcan brings vcan0 up; the emulator and the daemon start; the daemon's unit becomes active/running
    only after its READY=1 (Type=notify), which comes once the torque cell is fresh;
  - the journal holds the daemon's structured JSON lines: rt_setup, every state change, every fault + code;
  - SIGSTOP -> the watchdog (WatchdogSec=2s) kills it, Restart= brings it back with a new run database, the
    old one intact, and the emulated drive sat at U = 0 through the gap (the emulator's truth);
  - systemctl stop -> the last DynoCommand on the bus is the safe one (candump);
  - a bad /etc/vvdyno-rt/config.yaml -> the unit fails with exit status 2, no restart loop, the journal
    names the field.

Marked ``systemd``: run in the systemd guest by default; VVDYNO_SYSTEMD_MODE=native runs them on a machine
booted with systemd (they install the units and overwrite /etc/vvdyno-rt there), else they skip with the
reason. Every failing assertion prints the units' status and journal tails.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import shutil
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

pytestmark = pytest.mark.systemd

ROOT = Path(__file__).resolve().parents[1]
UNITS = ("vvdyno-vcan.service", "vvdyno-emulator.service", "vvdyno-rt.service")
RT = "vvdyno-rt.service"
EMU = "vvdyno-emulator.service"
ETC = Path("/etc/vvdyno-rt")
RUNS = Path("/var/lib/vvdyno-rt/runs")
TRUTHS = Path("/var/lib/vvdyno-emulator")
INSTALL_EXE = Path("/opt/vvdyno-rt/bin/vvdyno-rt")
DYNO_COMMAND_ID = 0x011
# Python in the TCG guest is ~20x slower than on the host: a daemon start (imports, RT set-up, fresh cell)
# takes 10-25 s there; waits are bounds for a step that never happens, not timing claims
START_S = 120.0
RATE_HZ = 100.0  # the guest's loop rate (tests/twoproc.py LOW_RATE_TUNING is the tuning for it)


def sh(*argv: str, check: bool = True, timeout: float = 180.0) -> subprocess.CompletedProcess:
    cp = subprocess.run(list(argv), capture_output=True, text=True, timeout=timeout)
    if check and cp.returncode != 0:
        raise AssertionError(f"{' '.join(argv)} -> {cp.returncode}\n{cp.stdout}\n{cp.stderr}\n{diag()}")
    return cp


def show(unit: str, *props: str, timestamp: str | None = None) -> dict[str, str]:
    argv = ["systemctl", "show", unit, *(f"--property={p}" for p in props)]
    if timestamp:
        argv.append(f"--timestamp={timestamp}")
    out = subprocess.run(argv, capture_output=True, text=True, timeout=60).stdout
    return dict(ln.split("=", 1) for ln in out.splitlines() if "=" in ln)


def journal(unit: str, invocation: str | None = None) -> list[dict]:
    """The unit's journal entries (systemd's own and the service's), MESSAGE decoded; `json` holds the
    service's structured line when the message is one."""
    argv = ["journalctl", "--no-pager", "-o", "json", "--output-fields=MESSAGE,_PID,__MONOTONIC_TIMESTAMP,"
            "_SYSTEMD_INVOCATION_ID,INVOCATION_ID,UNIT,_SYSTEMD_UNIT", "-u", unit]
    out = subprocess.run(argv, capture_output=True, text=True, timeout=60).stdout
    entries = []
    for ln in out.splitlines():
        try:
            e = json.loads(ln)
        except ValueError:
            continue
        m = e.get("MESSAGE")
        if isinstance(m, list):  # non-UTF-8 messages come as byte arrays
            m = bytes(m).decode(errors="replace")
        e["MESSAGE"] = m or ""
        inv = e.get("_SYSTEMD_INVOCATION_ID") or e.get("INVOCATION_ID")
        if invocation and inv != invocation:
            continue
        try:
            js = json.loads(e["MESSAGE"])
            e["json"] = js if isinstance(js, dict) else None
        except ValueError:
            e["json"] = None
        entries.append(e)
    return entries


def events(unit: str, invocation: str) -> list[dict]:
    return [e["json"] for e in journal(unit, invocation) if e["json"] is not None]


def diag() -> str:
    """What a failing assertion shows: both units' status and the last journal lines of each."""
    out = []
    for u in (RT, EMU):
        st = subprocess.run(["systemctl", "status", "--no-pager", "-l", "-n", "0", u], capture_output=True, text=True,
                            timeout=60)
        jr = subprocess.run(["journalctl", "--no-pager", "-n", "40", "-u", u], capture_output=True, text=True,
                            timeout=60)
        out.append(f"--- systemctl status {u}\n{st.stdout}{st.stderr}--- journalctl -u {u} (last 40)\n{jr.stdout}")
    return "\n".join(out)


def wait(pred, timeout: float, what: str, step: float = 0.2):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        v = pred()
        if v:
            return v
        time.sleep(step)
    raise AssertionError(f"{what}: not within {timeout:.0f} s\n{diag()}")


def active_running(unit: str) -> bool:
    p = show(unit, "ActiveState", "SubState")
    return p.get("ActiveState") == "active" and p.get("SubState") == "running"


def state_reached(invocation: str, to: str) -> dict | None:
    return next((e for e in events(RT, invocation) if e.get("event") == "state" and e.get("to") == to), None)


def utc(ts: str) -> dt.datetime:
    """A structlog ISO timestamp or systemd's --timestamp=us+utc ('Wed 2026-12-16 04:05:01.123456 UTC')."""
    ts = ts.strip()
    if ts.endswith(" UTC"):
        return dt.datetime.strptime(" ".join(ts.split()[1:3]), "%Y-%m-%d %H:%M:%S.%f").replace(tzinfo=dt.timezone.utc)
    return dt.datetime.fromisoformat(ts.replace("Z", "+00:00"))


def newest(d: Path, pattern: str) -> Path | None:
    """The newest run database / truth file: their names carry the UTC start to the µs."""
    files = sorted(d.glob(pattern))
    return files[-1] if files else None


# ----------------------------------------------------------------------------------------------------- set-up
def bench_config() -> dict:
    """The paper rig as a bench on vcan0 at the guest's 100 Hz, autostart (no automation system here)."""
    sys.path.insert(0, str(Path(__file__).parent))
    from twoproc import LOW_RATE_LIMITS, LOW_RATE_TUNING
    from vvdyno_rt.config import dump_yaml, load_config

    sets = ["can.interface=socketcan", "can.channel=vcan0", f"loop.rate_hz={RATE_HZ}",
            # 20 periods: the TCG guest stalls a process for tens of ms (tests/test_vcan_faults.py)
            f"supervisor.stale_ms={20 * 1000.0 / RATE_HZ}", "supervisor.autostart=true", *LOW_RATE_TUNING,
            *LOW_RATE_LIMITS]
    return yaml.safe_load(dump_yaml(load_config([ROOT / "config/paper-rig.yaml"], sets)))


def plant_config() -> dict:
    pc = yaml.safe_load((ROOT / "config/plant/paper-rig.yaml").read_text())
    # the drive's command timeout: a few command periods (10 ms is one period at the guest's 100 Hz)
    pc.setdefault("actuator", {})["command_timeout_ms"] = 3 * 1000.0 / RATE_HZ
    return pc


@pytest.fixture(scope="module")
def installed():
    """Install as docs/loop.md says: the units into /etc/systemd/system, the config into /etc/vvdyno-rt."""
    # the console script as pip would write it, for this interpreter and this checkout (an editable install
    # may point at another clone)
    INSTALL_EXE.parent.mkdir(parents=True, exist_ok=True)
    if INSTALL_EXE.is_symlink() or INSTALL_EXE.exists():
        INSTALL_EXE.unlink()
    INSTALL_EXE.write_text(f"#!{sys.executable}\nimport sys\nsys.path.insert(0, {str(ROOT)!r})\n"
                           "from vvdyno_rt.cli import main\nsys.exit(main())\n")
    INSTALL_EXE.chmod(0o755)
    ETC.mkdir(parents=True, exist_ok=True)
    (ETC / "config.yaml").write_text(yaml.safe_dump(bench_config(), sort_keys=False))
    (ETC / "plant.yaml").write_text(yaml.safe_dump(plant_config(), sort_keys=False))
    for u in UNITS:
        shutil.copy(ROOT / "systemd" / u, Path("/etc/systemd/system") / u)
    sh("systemctl", "daemon-reload")
    yield
    sh("systemctl", "stop", RT, EMU, "vvdyno-vcan.service", check=False)


@pytest.fixture
def running(installed):
    """vcan0, the emulator and the daemon up, the daemon RUNNING (its journal says so)."""
    sh("systemctl", "start", "vvdyno-vcan.service", EMU)
    if not active_running(RT):
        sh("systemctl", "reset-failed", RT, check=False)
        sh("systemctl", "start", RT)
    inv = show(RT, "InvocationID")["InvocationID"]
    wait(lambda: state_reached(inv, "RUNNING"), START_S, "the daemon RUNNING")
    return inv


# ----------------------------------------------------------------------------------------------------- tests
def test_units_bring_up_the_bus_and_the_daemon_is_active_only_after_ready(installed, record_property):
    sh("systemctl", "stop", RT, EMU, "vvdyno-vcan.service", check=False)
    assert not Path("/sys/class/net/vcan0").exists(), "vcan0 still there after vvdyno-vcan stop (ExecStop)"
    sh("systemctl", "start", "vvdyno-vcan.service")
    flags = int(Path("/sys/class/net/vcan0/flags").read_text(), 16)
    assert flags & 1, "vvdyno-vcan.service left vcan0 down"
    assert int(Path("/sys/class/net/vcan0/tx_queue_len").read_text()) == 1000
    sh("systemctl", "start", EMU)
    assert active_running(EMU), diag()
    sh("systemctl", "start", "--no-block", RT)
    seen = []

    def up():
        p = show(RT, "ActiveState", "SubState")
        seen.append((p.get("ActiveState"), p.get("SubState")))
        return seen[-1] == ("active", "running")

    wait(up, START_S, "vvdyno-rt active/running", step=0.1)
    # Type=notify: the unit sat in activating/start while the daemon imported, opened the bus, waited for the cell
    assert ("activating", "start") in seen, seen
    p = show(RT, "InvocationID", "ActiveEnterTimestamp", "ExecMainStartTimestamp", timestamp="us+utc")
    ready = state_reached(p["InvocationID"], "READY")
    assert ready is not None, f"no state->READY line in the journal\n{diag()}"
    t_exec, t_ready, t_active = utc(p["ExecMainStartTimestamp"]), utc(ready["timestamp"]), utc(p["ActiveEnterTimestamp"])
    # the daemon logs the READY state on the tick it sends READY=1: the unit became active after it, not at exec
    assert t_exec < t_ready <= t_active, (t_exec, t_ready, t_active)
    record_property("exec_to_ready_s", round((t_ready - t_exec).total_seconds(), 2))
    record_property("ready_to_active_ms", round((t_active - t_ready).total_seconds() * 1e3, 1))


def test_journal_holds_rt_setup_every_state_change_and_the_fault_with_its_code(running):
    inv = running
    sh("systemctl", "kill", "--kill-who=main", "-s", "SIGUSR1", EMU)  # the emulator's torque cell goes silent
    try:
        fault = wait(lambda: next((e for e in events(RT, inv) if e.get("event") == "fault"), None), 60.0,
                     "a fault line after the torque cell went silent")
    finally:
        sh("systemctl", "kill", "--kill-who=main", "-s", "SIGUSR1", EMU)  # cell back
    ev = events(RT, inv)
    setup = [e for e in ev if e.get("event") == "rt_setup"]
    assert setup and "granted" in setup[0] and "refused" in setup[0], ev[:5]
    states = [(e["from"], e["to"]) for e in ev if e.get("event") == "state"]
    # start-up, then (a loaded guest may add gap resumes RUNNING -> READY -> RUNNING, each logged) the fault
    assert states[:2] == [("WAIT_SENSORS", "READY"), ("READY", "RUNNING")], (states, diag())
    to_fault = [i for i, (a, b) in enumerate(states) if b == "FAULT"]
    assert to_fault and all(b in ("READY", "RUNNING") for _, b in states[2:to_fault[0]]), (states, diag())
    gaps = [e for e in ev if e.get("event") == "state" and e.get("reason") == "gap"]
    assert all("gap_ms" in e for e in gaps), gaps
    assert fault["fault"] == "STALE_SENSOR" and fault["code"] == 1 and fault["level"] == "error", fault
    assert "age_ms" in fault and "t_s" in fault and "timestamp" in fault, fault
    # the daemon's own lines are one format: JSON objects with an event and a level
    # (this invocation's main process: the PID of its rt_setup line -- not MainPID now, which a watchdog restart
    # in a starved guest would have moved on to the next invocation)
    lines = journal(RT, inv)
    pid = next((str(e.get("_PID")) for e in lines if e["json"] and e["json"].get("event") == "rt_setup"), None)
    own = [e for e in lines if pid is not None and str(e.get("_PID")) == pid]
    assert own and all(e["json"] and "event" in e["json"] and "level" in e["json"] for e in own), \
        ([e["MESSAGE"] for e in own if not e["json"]][:5], pid, show(RT, "MainPID", "NRestarts", "InvocationID"), diag())
    # the fault stays latched: the watchdog test next stops the process and its restart is the next RUNNING (a
    # restart here would cost another ~25 s guest start)


def _truth_rows(path: Path, t_from_ns: int) -> list[tuple[int, float]]:
    con = sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=10)
    try:
        return con.execute("SELECT t_mono_ns, u_applied FROM truth WHERE t_mono_ns >= ? ORDER BY k",
                           (t_from_ns,)).fetchall()
    finally:
        con.close()


def test_watchdog_kills_a_stopped_daemon_restart_brings_it_back_with_a_new_run_database(running, record_property):
    before = show(RT, "MainPID", "NRestarts", "InvocationID")
    old_db = newest(RUNS, "run-*.sqlite")
    truth = newest(TRUTHS, "truth-*.sqlite")
    assert old_db is not None and truth is not None, (list(RUNS.glob("*")), list(TRUTHS.glob("*")))
    time.sleep(1.0)  # some ticks of this run in its database
    sh("systemctl", "kill", "-s", "SIGSTOP", RT)  # PID 1 has signalled every process of the unit when it returns
    t_stop = time.monotonic_ns()
    wait(lambda: int(show(RT, "NRestarts")["NRestarts"]) > int(before["NRestarts"]), 60.0, "a watchdog restart")
    new_inv = wait(lambda: (lambda p: p["InvocationID"] if p["InvocationID"] != before["InvocationID"]
                            and active_running(RT) else None)(show(RT, "InvocationID")), START_S,
                   "the restarted daemon active")
    wait(lambda: state_reached(new_inv, "RUNNING"), START_S, "the restarted daemon RUNNING")
    t_back = time.monotonic_ns()
    sysd = [e for e in journal(RT) if "Watchdog timeout" in e["MESSAGE"]]
    assert sysd, f"no 'Watchdog timeout' from systemd in the unit's journal\n{diag()}"
    t_dog = int(sysd[-1]["__MONOTONIC_TIMESTAMP"]) * 1000
    assert show(RT, "MainPID")["MainPID"] != before["MainPID"]
    # a new run database for the new start; the old one intact and holding its run
    new_db = newest(RUNS, "run-*.sqlite")
    assert new_db is not None and new_db != old_db, (old_db, sorted(p.name for p in RUNS.iterdir()), diag())
    con = sqlite3.connect(f"file:{old_db}?mode=ro", uri=True)
    try:
        assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        n_old = con.execute("SELECT COUNT(*) FROM samples").fetchone()[0]
        meta = dict(con.execute("SELECT key, value FROM meta").fetchall())
    finally:
        con.close()
    assert n_old > 0.5 * RATE_HZ and meta.get("config_yaml"), (n_old, sorted(meta))
    # how it ended, written by ExecStopPost (vvdyno-rt finalize) from systemd's SERVICE_RESULT
    if "watchdog" not in meta.get("outcome", ""):
        pytest.fail(f"the old run's outcome is {meta.get('outcome')!r}, not systemd's watchdog result (ExecStopPost "
                    f"finalize)\n{diag()}", pytrace=False)
    # the emulated drive through the gap: U = 0 from its own timeout until the new daemon drives it again
    timeout_ns = int(3 * 1e9 / RATE_HZ) + int(2e9 / RATE_HZ)  # the drive's timeout + the last command in flight
    rows = _truth_rows(truth, t_stop + timeout_ns)
    resumed = next((t for t, u in rows if u != 0.0), None)
    assert resumed is not None and resumed > t_dog, "the drive never saw the new daemon's commands\n" + diag()
    gap = [u for t, u in rows if t < resumed]
    assert gap and all(u == 0.0 for u in gap)
    record_property("sigstop_to_watchdog_kill_s", round((t_dog - t_stop) * 1e-9, 2))
    record_property("sigstop_to_restarted_running_s", round((t_back - t_stop) * 1e-9, 1))
    record_property("drive_u0_gap_s", round((resumed - t_stop) * 1e-9, 2))
    record_property("drive_u0_gap_steps", len(gap))
    record_property("old_run_samples", n_old)
    record_property("old_run_outcome", meta.get("outcome"))


def test_stop_leaves_the_safe_command_last_on_the_bus(running):
    from vvdyno_rt.bus.codec import Codec
    from vvdyno_rt.bus.config import CanConfig

    log = Path(os.environ.get("TMPDIR", "/tmp")) / "vvdyno-candump.log"
    with open(log, "w") as f:
        dump = subprocess.Popen(["candump", "-L", f"vcan0,{DYNO_COMMAND_ID:03X}:7FF"], stdout=f,
                                stderr=subprocess.STDOUT)
    try:
        time.sleep(2.0)
        sh("systemctl", "stop", RT)
        time.sleep(0.5)
    finally:
        dump.terminate()
        dump.wait(10)
    p = show(RT, "ActiveState", "Result", "ExecMainStatus")
    assert p["ActiveState"] == "inactive" and p["Result"] == "success" and p["ExecMainStatus"] == "0", (p, diag())
    msg = Codec(CanConfig()).messages["DynoCommand"]
    frames = []
    for ln in log.read_text().splitlines():
        parts = ln.split()
        if len(parts) == 3 and "#" in parts[2]:
            frames.append(msg.decode(bytes.fromhex(parts[2].split("#", 1)[1]), decode_choices=False))
    assert len(frames) > 0.5 * RATE_HZ, log.read_text()[-2000:]
    assert any(d["DC_Enable"] == 1 for d in frames), "no enabled command before the stop"
    assert frames[-1]["DC_U"] == 0.0 and frames[-1]["DC_Enable"] == 0, frames[-3:]


def test_bad_config_fails_the_unit_with_status_2_and_the_journal_names_the_field(installed):
    good = (ETC / "config.yaml").read_text()
    bad = yaml.safe_load(good)
    bad["vehicle"]["mass_kg"] = -1500.0
    sh("systemctl", "stop", RT, check=False)
    sh("systemctl", "reset-failed", RT, check=False)
    n0 = int(show(RT, "NRestarts")["NRestarts"])
    (ETC / "config.yaml").write_text(yaml.safe_dump(bad, sort_keys=False))
    try:
        cp = sh("systemctl", "start", RT, check=False)
        assert cp.returncode != 0, "systemctl start succeeded with a bad config"
        time.sleep(3.0)  # past RestartSec: a restart would show now
        p = show(RT, "ActiveState", "Result", "ExecMainStatus", "NRestarts", "InvocationID")
        assert p["ActiveState"] == "failed" and p["Result"] == "exit-code" and p["ExecMainStatus"] == "2", (p, diag())
        assert int(p["NRestarts"]) == n0, "a bad config was restarted (RestartPreventExitStatus=2)"
        text = "\n".join(e["MESSAGE"] for e in journal(RT, p["InvocationID"]))
        assert "vehicle.mass_kg" in text and "Traceback" not in text, text
    finally:
        (ETC / "config.yaml").write_text(good)
        sh("systemctl", "reset-failed", RT, check=False)
