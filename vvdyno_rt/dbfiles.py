"""A closed run database as one file: the logger writes it in WAL mode (crash-safe, readable while it is written);
once the run is over, the WAL is checkpointed into the main file and the journal mode set back to DELETE, so no
``-wal`` / ``-shm`` files stay beside it (a read-only reader, as `report` and `export` are, can never remove them)."""

from __future__ import annotations

import sqlite3
from pathlib import Path


def settle(path: str | Path) -> str | None:
    """Checkpoint and leave WAL mode; None when done, else why not (the database is still open elsewhere, or
    gone). Never raises: a run database that could not be settled is still a valid WAL database."""
    p = Path(path)
    if not p.is_file():
        return f"{p}: no such file"
    try:
        con = sqlite3.connect(str(p), timeout=2.0)
        try:
            con.execute("PRAGMA wal_checkpoint(TRUNCATE)")
            mode = con.execute("PRAGMA journal_mode=DELETE").fetchone()[0]
        finally:
            con.close()
    except sqlite3.Error as e:
        return f"{p}: {type(e).__name__}: {e}"
    return None if str(mode).lower() == "delete" else f"{p}: journal mode stays {mode} (open in another process)"
