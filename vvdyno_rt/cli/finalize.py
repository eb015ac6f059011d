"""Record how the newest run ended when the daemon could not say it itself (killed by the watchdog, SIGKILL, a
crash): the unit's ExecStopPost. systemd passes SERVICE_RESULT, EXIT_CODE and EXIT_STATUS in the environment.
A run database that already holds its outcome (the daemon stopped normally) is left as it is."""

from __future__ import annotations

import json
import os
import sqlite3
import sys
from pathlib import Path

HELP = "record how the last run ended (the systemd unit's ExecStopPost)"


def add_arguments(p) -> None:
    p.add_argument("--db-dir", metavar="DIR", required=True, help="the daemon's --db-dir")
    p.add_argument("--json", action="store_true")


def run(args) -> int:
    d = Path(args.db_dir)
    runs = sorted(d.glob("run-*.sqlite")) if d.is_dir() else []
    if not runs:
        print(f"vvdyno-rt finalize: no run database in {d}", file=sys.stderr)
        return 0  # nothing ran (e.g. a bad config exited before creating one)
    db = runs[-1]
    result = os.environ.get("SERVICE_RESULT", "unknown")
    how = " ".join(x for x in (os.environ.get("EXIT_CODE"), os.environ.get("EXIT_STATUS")) if x)
    from vvdyno_rt.telemetry.rundb import RunDB, read_meta

    _release(db)
    try:
        prev = read_meta(db).get("outcome")
        if prev is not None and not str(prev).startswith("killed"):
            return 0  # the daemon wrote it ("stopped: ...", "failed: ...")
        outcome = f"killed: systemd result {result}" + (f" ({how})" if how else "")
        if prev is not None:  # the logger saw the daemon die; keep what it counted
            outcome += f"; logger: {prev}"
        with RunDB(db, new=False) as rdb:
            rdb.set_meta("outcome", outcome)
    except (sqlite3.Error, OSError) as e:
        print(f"vvdyno-rt finalize: {db}: {e}", file=sys.stderr)
        return 1
    print(json.dumps({"event": "finalize", "db": str(db), "outcome": outcome}), file=sys.stderr)
    return 0


def _release(db: Path) -> None:
    """ExecStopPost runs before systemd's final SIGKILL of the unit's other processes (KillMode=mixed): the dead
    daemon's logger may still hold the run database's write lock -- stopped with the daemon (the watchdog's
    case: SIGSTOP went to the whole unit) or never told to stop. Its producer is gone and it would be killed
    next anyway: kill it now, so the outcome can be written."""
    import signal
    import time

    targets = {str(db.resolve()), str(db.resolve()) + "-wal"}
    pids = []
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit() or int(proc.name) == os.getpid():
            continue
        try:
            if b"vvdyno_rt.telemetry.logger" not in (proc / "cmdline").read_bytes():
                continue
            if any(os.readlink(fd) in targets for fd in (proc / "fd").iterdir()):
                pids.append(int(proc.name))
        except OSError:
            continue
    for pid in pids:
        try:
            os.kill(pid, signal.SIGKILL)
        except OSError:
            pass
    end = time.monotonic() + 5.0
    while pids and time.monotonic() < end and any(Path(f"/proc/{p}").exists() and
                                                    "Z" not in _state(p) for p in pids):
        time.sleep(0.05)
    if pids:
        print(json.dumps({"event": "finalize_killed_logger", "pids": pids, "db": str(db)}), file=sys.stderr)


def _state(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return "Z"
