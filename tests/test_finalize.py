"""`vvdyno-rt finalize` (the unit's ExecStopPost): how a killed daemon's run ended, from systemd's result, even
while the dead daemon's logger still holds the run database's write lock (ExecStopPost runs before systemd's
final SIGKILL of the unit's other processes)."""

import os
import subprocess
import sys
import time

from vvdyno_rt.telemetry.rundb import RunDB, read_meta

HOLDER = """
import sqlite3, sys, time
con = sqlite3.connect(sys.argv[1])
con.execute("INSERT OR REPLACE INTO meta VALUES ('x', '1')")  # a write transaction left open, as the logger's
print("locked", flush=True)
time.sleep(120)
"""


def test_finalize_writes_systemds_result_past_a_stale_logger_lock(tmp_path):
    db = tmp_path / "run-20261216T000000.000000Z.sqlite"
    with RunDB(db) as r:
        r.set_meta("mode", "daemon")  # no outcome: the daemon was killed before it could write one
    # a process that looks like the logger (its argv names the module) holding the write lock
    holder = subprocess.Popen([sys.executable, "-c", HOLDER, str(db), "vvdyno_rt.telemetry.logger"],
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        env = {**os.environ, "SERVICE_RESULT": "watchdog", "EXIT_CODE": "killed", "EXIT_STATUS": "ABRT"}
        t0 = time.monotonic()
        cp = subprocess.run([sys.executable, "-m", "vvdyno_rt", "finalize", "--db-dir", str(tmp_path)], env=env,
                            capture_output=True, text=True, timeout=60)
        assert cp.returncode == 0, cp.stderr
        assert holder.wait(10) == -9  # the stale lock holder was killed
        assert time.monotonic() - t0 < 30
    finally:
        if holder.poll() is None:
            holder.kill()
    assert read_meta(db)["outcome"] == "killed: systemd result watchdog (killed ABRT)"


def test_finalize_leaves_an_outcome_the_daemon_wrote(tmp_path):
    db = tmp_path / "run-20261216T000000.000000Z.sqlite"
    with RunDB(db) as r:
        r.set_meta("outcome", "stopped: SIGTERM")
    env = {**os.environ, "SERVICE_RESULT": "success"}
    cp = subprocess.run([sys.executable, "-m", "vvdyno_rt", "finalize", "--db-dir", str(tmp_path)], env=env,
                        capture_output=True, text=True, timeout=60)
    assert cp.returncode == 0, cp.stderr
    assert read_meta(db)["outcome"] == "stopped: SIGTERM"
