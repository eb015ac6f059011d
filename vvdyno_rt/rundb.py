"""The run database: one SQLite file per run (WAL, batched commits).

Schema (fixed; later tools read it by these names):
  meta(key TEXT, value TEXT)                     config_yaml, plant_yaml, version, started_utc, mode, outcome, ...
  samples(tick, t_s, w_rad_s, ... v_cycle_mps)   one row per control tick
  events(t_s, level, event, detail_json)         state changes, faults, RT grants, ...

Truth columns (w_true_rad_s, t_veh_true_nm, t_dyno_true_nm, v_cycle_mps) are NULL on a real rig.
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


SAMPLE_COLUMNS: tuple[str, ...] = Sample._fields
TRUTH_COLUMNS: tuple[str, ...] = SAMPLE_COLUMNS[-4:]
_INT_COLUMNS = {"tick", "state", "flags"}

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
        self._con.commit()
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
    """All samples as a dict of numpy arrays (NULL -> nan), ordered by tick."""
    import numpy as np

    con = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    try:
        rows = con.execute(f"SELECT {', '.join(columns)} FROM samples ORDER BY tick").fetchall()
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
