"""The run database: one SQLite file per run (WAL while written, one file once settled) -- and the only writer
of its schema and of the emulator's truth file.

Schema (fixed; later tools read it by these names):
  meta(key TEXT, value TEXT)                     config_yaml, plant_yaml, version, started_utc, mode, outcome, ...
  samples(tick, t_s, w_rad_s, ... v_cycle_mps)   one row per control tick (Sample)
  events(t_s, level, event, detail_json)         state changes, faults, RT grants, ...
  plant_truth(k, t_mono_ns, w_true_rad_s, t_veh_true_nm)   a real-time emulated run's plant steps (demo)

Truth columns (w_true_rad_s, t_veh_true_nm, t_dyno_true_nm, v_cycle_mps, w_dyno_true_rad_s) are NULL on a real
rig; for a run against the emulator process they are merged from its truth file (TruthWriter / merge_truth) on the
shared CLOCK_MONOTONIC. w_true_rad_s is the vehicle (transmission) side's speed, w_dyno_true_rad_s the dyno side's:
the same on a rigid shaft, apart by the twist on a compliant one (plant.shaft.resonance_hz). A database written
before w_dyno_true_rad_s existed reads it as NULL (read_samples).
"""

from __future__ import annotations

import json
import math
import os
import sqlite3
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import NamedTuple

class Sample(NamedTuple):
    """One control tick's record: the row of ``samples``, and what the daemon pushes through the telemetry ring.
    The truth columns are the emulator's (NaN / NULL on a real rig; the offline sim fills them)."""

    tick: int
    t_s: float
    w_rad_s: float
    w_v_rad_s: float
    t_meas_nm: float
    t_veh_hat_nm: float
    t_ff_nm: float
    u_ff: float
    u_fb: float
    u: float
    dp_pa: float
    state: int
    flags: int
    period_us: float
    compute_us: float  # NaN offline (no wall clock is recorded)
    w_true_rad_s: float = math.nan
    t_veh_true_nm: float = math.nan
    t_dyno_true_nm: float = math.nan
    v_cycle_mps: float = math.nan
    w_dyno_true_rad_s: float = math.nan  # the dyno side of the shaft (= w_true_rad_s on a rigid shaft)


SAMPLE_COLUMNS: tuple[str, ...] = Sample._fields
SAMPLE_TRUTH_COLUMNS: tuple[str, ...] = SAMPLE_COLUMNS[-5:]  # the emulator's, NULL on a real rig
_INT_COLUMNS = {"tick", "state", "flags"}
_LATER_TRUTH_COLUMNS = {"w_dyno_true_rad_s"}  # added after databases were written: read as NULL where absent

_SCHEMA = (
    "CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT)",
    "CREATE TABLE IF NOT EXISTS samples ("
    + ", ".join(f"{c} {'INTEGER' if c in _INT_COLUMNS else 'REAL'}" for c in SAMPLE_COLUMNS)
    + ")",
    "CREATE TABLE IF NOT EXISTS events (t_s REAL, level TEXT, event TEXT, detail_json TEXT)",
)
_INSERT_SAMPLE = f"INSERT INTO samples ({', '.join(SAMPLE_COLUMNS)}) VALUES ({', '.join('?' * len(SAMPLE_COLUMNS))})"


class RunDBExists(FileExistsError):
    pass


def check_new(path: str | os.PathLike[str]) -> None:
    """A run database holds one run: an existing non-empty file is refused (appending would mix two runs'
    ticks, and every metric computed over them would be garbage)."""
    p = Path(path)
    if p.exists() and p.stat().st_size > 0:
        raise RunDBExists(f"run database {p} already exists: it holds one run; give a new --db path or remove it")


class RunDB:
    """Writer for one run database. Not for the RT process: the logger process or the offline sim owns it."""

    def __init__(self, path: str | os.PathLike[str], *, new: bool = True):
        """new: the run's first writer (an existing non-empty file is refused); False: add to the run's database."""
        self.path = Path(path)
        if new:
            check_new(self.path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._con = sqlite3.connect(str(self.path))
        self._con.execute("PRAGMA journal_mode=WAL")
        self._con.execute("PRAGMA synchronous=NORMAL")
        for stmt in _SCHEMA:
            self._con.execute(stmt)
        self._con.commit()

    def set_meta(self, key: str, value: object) -> None:
        if not isinstance(value, str):
            value = json.dumps(value, sort_keys=True)
        self._con.execute("INSERT OR REPLACE INTO meta (key, value) VALUES (?, ?)", (key, value))

    def insert_samples(self, rows: Iterable[Sequence[object]]) -> None:
        self._con.executemany(_INSERT_SAMPLE, rows)

    def event(self, t_s: float, level: str, event: str, detail: dict | None = None) -> None:
        self._con.execute(
            "INSERT INTO events (t_s, level, event, detail_json) VALUES (?, ?, ?, ?)",
            (t_s, level, event, json.dumps(detail or {}, sort_keys=True, default=str)),
        )

    def commit(self) -> None:
        self._con.commit()

    def close(self) -> None:
        """Commit and close, settled: the WAL checkpointed into the file and WAL mode left (as settle()), so a
        later read-only reader (report, export) leaves no -wal / -shm beside it. Another connection still open
        (the run's other writer) keeps WAL mode: its own settle() at the end does it."""
        self._con.commit()
        try:
            self._con.execute("PRAGMA busy_timeout=100")  # not sqlite3's 5 s at a shutdown when another has it open
            self._con.execute("PRAGMA journal_mode=DELETE")
        except sqlite3.Error:  # locked by another connection: stays a valid WAL database
            pass
        self._con.close()

    def __enter__(self) -> RunDB:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_meta(path: str | os.PathLike[str]) -> dict[str, str]:
    con = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    try:
        return dict(con.execute("SELECT key, value FROM meta").fetchall())
    finally:
        con.close()


def read_samples(path: str | os.PathLike[str], columns: Sequence[str] = SAMPLE_COLUMNS):
    """All samples as a dict of numpy arrays (NULL -> nan), ordered by tick. A truth column the database predates
    (w_dyno_true_rad_s) reads as NULL; any other missing column is an error naming it."""
    import numpy as np

    con = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    try:
        have = {r[1] for r in con.execute("PRAGMA table_info(samples)")}
        missing = [c for c in columns if c not in have]
        if [c for c in missing if c not in _LATER_TRUTH_COLUMNS]:
            raise ValueError(f"{path}: the samples table has no column(s) {', '.join(missing)}: not a vvdyno-rt run "
                             "database, or one from a version before them")
        sel = ", ".join("NULL" if c in missing else c for c in columns)
        rows = con.execute(f"SELECT {sel} FROM samples ORDER BY tick").fetchall()
    finally:
        con.close()
    if not rows:
        return {c: np.zeros(0) for c in columns}
    arr = np.array(rows, dtype=float)  # None -> nan
    return {c: arr[:, i] for i, c in enumerate(columns)}


def read_events(path: str | os.PathLike[str]) -> list[tuple[float, str, str, dict]]:
    con = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    try:
        rows = con.execute("SELECT t_s, level, event, detail_json FROM events ORDER BY rowid").fetchall()
    finally:
        con.close()
    return [(t, lv, ev, json.loads(d) if d else {}) for t, lv, ev, d in rows]


# --------------------------------------------------------------------------------------------------
# Closing: one file
# --------------------------------------------------------------------------------------------------
def settle(path: str | os.PathLike[str]) -> str | None:
    """A closed run database as one file: checkpoint the WAL into the main file and leave WAL mode, so no
    ``-wal`` / ``-shm`` stay beside it (a read-only reader, as `report` and `export` are, can never remove them).
    None when done, else why not (open in another process, or gone). Never raises: a database that could not be
    settled is still a valid WAL database."""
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


# --------------------------------------------------------------------------------------------------
# The emulator's truth file, and its merge into a run database
# --------------------------------------------------------------------------------------------------
#: one row per plant step of the emulator process
TRUTH_FILE_COLUMNS = ("k", "t_mono_ns", "t_s", "w_true_rad_s", "t_veh_true_nm", "t_dyno_true_nm", "v_cycle_mps",
                      "u_applied", "dp_pa", "w_dyno_true_rad_s")
PLANT_TABLE = "plant_truth"


class TruthWriter:
    """The emulator's truth file (a small SQLite file; a test/bench artifact written from the plant's loop: no
    fsync per commit -- a 10 s batch used to stall the loop ~20 ms; 100 rows every 0.1 s cost ~0.1 ms)."""

    def __init__(self, path: str | os.PathLike[str]):
        self.path = Path(path)
        self._con: sqlite3.Connection | None = None

    def append(self, rows: Sequence[Sequence[object]]) -> None:
        if self._con is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._con = sqlite3.connect(str(self.path))
            self._con.execute("PRAGMA journal_mode=WAL")
            self._con.execute("PRAGMA synchronous=OFF")
            self._con.execute(f"CREATE TABLE IF NOT EXISTS truth ({', '.join(TRUTH_FILE_COLUMNS)})")
        self._con.executemany(f"INSERT INTO truth VALUES ({', '.join('?' * len(TRUTH_FILE_COLUMNS))})", rows)
        self._con.commit()

    def close(self) -> None:
        if self._con is not None:
            self._con.close()
            self._con = None


def read_truth(path: str | os.PathLike[str]) -> dict:
    import numpy as np

    con = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    try:
        rows = con.execute(f"SELECT {', '.join(TRUTH_FILE_COLUMNS)} FROM truth ORDER BY k").fetchall()
    finally:
        con.close()
    arr = np.array(rows, dtype=float) if rows else np.zeros((0, len(TRUTH_FILE_COLUMNS)))
    return {c: arr[:, i] for i, c in enumerate(TRUTH_FILE_COLUMNS)}


def merge_truth(db_path: str | os.PathLike[str], truth_path: str | os.PathLike[str], t0_monotonic_ns: int) -> int:
    """Fill the truth columns of a daemon's run database from the emulator's truth, matched on the
    shared CLOCK_MONOTONIC (both processes on one machine). Returns the number of rows updated."""
    import numpy as np

    tr = read_truth(truth_path)
    if len(tr["k"]) < 2:
        return 0
    con = sqlite3.connect(str(db_path))
    try:
        rows = con.execute("SELECT rowid, t_s FROM samples").fetchall()
        if not rows:
            return 0
        rowid = [r[0] for r in rows]
        t_mono = np.array([r[1] for r in rows]) + t0_monotonic_ns * 1e-9
        tt = tr["t_mono_ns"] * 1e-9
        vals = [np.interp(t_mono, tt, tr[c]) for c in SAMPLE_TRUTH_COLUMNS]
        inside = (t_mono >= tt[0]) & (t_mono <= tt[-1])
        upd = [tuple(float(v[i]) if inside[i] else None for v in vals) + (rowid[i],) for i in range(len(rowid))]
        con.executemany(f"UPDATE samples SET {', '.join(c + ' = ?' for c in SAMPLE_TRUTH_COLUMNS)} WHERE rowid = ?",
                        upd)
        con.commit()
        return int(inside.sum())
    finally:
        con.close()


def store_plant_truth(db_path: str | os.PathLike[str], truth: dict, dt_s: float) -> int:
    """Copy the emulator's truth rows (read_truth) into the run database as ``plant_truth`` (k, t_mono_ns,
    w_true_rad_s, t_veh_true_nm) and its step in meta ``plant_dt_s``: the plant's own clock for road fidelity
    (fidelity.py); the number of rows."""
    import numpy as np

    cols = ("k", "t_mono_ns", "w_true_rad_s", "t_veh_true_nm")
    n = len(truth["k"])
    con = sqlite3.connect(str(db_path))
    try:
        con.execute(f"DROP TABLE IF EXISTS {PLANT_TABLE}")
        con.execute(f"CREATE TABLE {PLANT_TABLE} (k INTEGER PRIMARY KEY, t_mono_ns INTEGER, w_true_rad_s REAL, "
                    "t_veh_true_nm REAL)")
        con.executemany(f"INSERT INTO {PLANT_TABLE} VALUES (?, ?, ?, ?)",
                        zip(*(truth[c].astype(np.int64 if c in ("k", "t_mono_ns") else float).tolist() for c in cols)))
        con.execute("INSERT OR REPLACE INTO meta(key, value) VALUES ('plant_dt_s', ?)", (repr(float(dt_s)),))
        con.commit()
    finally:
        con.close()
    return n


def read_plant_truth(db_path: str | os.PathLike[str]) -> tuple[dict, float] | None:
    """(columns, plant dt) from a run database, or None when it has no plant clock (a sim, a real rig)."""
    import numpy as np

    con = sqlite3.connect(f"file:{db_path}?mode=ro", uri=True)
    try:
        if not con.execute("SELECT 1 FROM sqlite_master WHERE type='table' AND name=?", (PLANT_TABLE,)).fetchone():
            return None
        rows = con.execute(f"SELECT k, t_mono_ns, w_true_rad_s, t_veh_true_nm FROM {PLANT_TABLE} ORDER BY k").fetchall()
        dt = con.execute("SELECT value FROM meta WHERE key='plant_dt_s'").fetchone()
    finally:
        con.close()
    if not rows or dt is None:
        return None
    a = np.array(rows, dtype=float)
    return {"k": a[:, 0], "t_mono_ns": a[:, 1], "w_true_rad_s": a[:, 2], "t_veh_true_nm": a[:, 3]}, float(dt[0])
