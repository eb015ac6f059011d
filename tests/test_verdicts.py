"""How `run` and `demo` end: one verdict line (completed / FAULT code at t / stopped by a signal / no torque cell)
and an exit code that says the same; the demo leaves no temporary directory and no -wal/-shm files behind."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from twoproc import kill_spawned

ENV_SKIP = {"VVDYNO_VCAN_MODE": "skip", "VVDYNO_SYSTEMD_MODE": "skip"}


@pytest.fixture(autouse=True)
def _no_leftovers():
    yield
    kill_spawned()


def _vvdyno(*argv, env=None, timeout=120.0):
    e = dict(os.environ, **ENV_SKIP, **(env or {}))
    return subprocess.run([sys.executable, "-m", "vvdyno_rt", *argv], capture_output=True, text=True, timeout=timeout,
                          env=e)


def test_run_on_the_in_process_default_bus_is_refused():
    r = _vvdyno("run", "--no-db", "--duration", "0.2")
    assert r.returncode == 2
    assert "can.interface is 'virtual'" in r.stderr and "--interface" in r.stderr


def test_run_that_never_sees_a_torque_cell_says_so_and_exits_1(tmp_path):
    from vvdyno_rt.bus.hub import CanHub

    with CanHub("verdict-silent", log_path=tmp_path / "hub.log") as url:
        r = _vvdyno("run", "--interface", "remote", "--channel", url, "--no-db", "--no-rt", "--duration", "0.5",
                    "--json")
    assert r.returncode == 1, r.stderr
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert summary["cells"] == 0 and "no torque-cell frame" in summary["verdict"]
    stop = [json.loads(ln) for ln in r.stderr.splitlines() if ln.startswith("{") and '"stop"' in ln]
    assert stop and stop[-1]["verdict"] == summary["verdict"]  # the journal's stop line carries it too


@pytest.mark.twoproc
def test_demo_fault_is_the_last_line_and_exit_3_and_leaves_no_files(tmp_path):
    """An overspeed limit below the cycle's start speed (UDDS x 0.65 starts at 1 m/s, ~127 rpm at the shaft):
    the daemon faults OVERSPEED as soon as it runs; the demo names the fault and its time on its last line."""
    db = tmp_path / "runs" / "demo.sqlite"
    tmpdir = tmp_path / "tmp"
    tmpdir.mkdir()
    r = _vvdyno("demo", "--duration", "4", "--set", "supervisor.overspeed_rpm=50", "--db", str(db),
                env={"TMPDIR": str(tmpdir)})
    assert r.returncode == 3, r.stdout + r.stderr
    last = r.stdout.strip().splitlines()[-1]
    assert last.startswith("demo: FAULT OVERSPEED (code 3) at t = "), r.stdout
    t_fault = float(last.split("at t = ")[1].split(" s")[0])
    from vvdyno_rt.telemetry.rundb import read_events

    ev = [e for e in read_events(db) if e[2] == "fault"]
    assert ev and ev[0][3]["fault"] == "OVERSPEED" and abs(ev[0][0] - t_fault) < 1e-3
    assert "  window " in r.stdout and "overrun_fraction" in r.stdout and "u_saturated_fraction" in r.stdout
    assert list(tmpdir.iterdir()) == []  # the demo's work directory (logs, truth, relay log) is gone
    assert sorted(p.name for p in db.parent.iterdir()) == ["demo.sqlite"]  # no -wal / -shm beside it


@pytest.mark.twoproc
def test_demo_stopped_by_sigint_says_so(tmp_path):
    db = tmp_path / "demo.sqlite"
    e = dict(os.environ, **ENV_SKIP)
    p = subprocess.Popen([sys.executable, "-m", "vvdyno_rt", "demo", "--duration", "20", "--db", str(db), "--json"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=e)
    try:
        # wait until the daemon's run database exists (it is running), then interrupt as Ctrl-C would
        for _ in range(600):
            if db.exists():
                break
            time.sleep(0.05)
        time.sleep(1.0)
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=90)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 130, err
    m = json.loads(out)
    assert m["verdict"].startswith("stopped by SIGINT at t = ") and m["fault"] == "NONE", m
    assert err.strip().splitlines()[-1] == f"demo: {m['verdict']}"
    from vvdyno_rt.telemetry.rundb import read_samples

    assert read_samples(db)["u"][-1] == 0.0  # the daemon was stopped the safe way (SIGTERM), not killed
