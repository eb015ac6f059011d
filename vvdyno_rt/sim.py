"""Offline closed-loop simulation: controller + plant in one process, no bus, as fast as the CPU allows.

Deterministic for a seed: the same config, plant config and seed give identical samples (no wall-clock
values are recorded; period_us is the nominal period and compute_us is NULL).
"""

from __future__ import annotations

import datetime as _dt
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import __version__, metrics
from .config import Config, PlantConfig, dump_yaml
from .control.core import Controller
from .cycles import Cycle, load_cycle
from .plant.emulator import Plant
from .rundb import SAMPLE_COLUMNS, RunDB

STATE_RUNNING = 2
_BATCH = 20000


@dataclass
class SimResult:
    metrics: dict
    samples: dict[str, np.ndarray] = field(repr=False)
    db: str | None


def default_db_path(kind: str = "sim", directory: str | Path = "runs") -> Path:
    """A new run database's path: <directory>/<kind>-<UTC stamp to the µs>.sqlite (one per start)."""
    stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%dT%H%M%S.%fZ")
    return Path(directory) / f"{kind}-{stamp}.sqlite"


def run(
    cfg: Config,
    plant_cfg: PlantConfig,
    *,
    duration_s: float | None = None,
    cycle: Cycle | None = None,
    db_path: str | Path | None = None,
    t_veh_profile=None,  # optional callable t -> T_veh demand replacing the driver (verification procedures)
    mode: str = "sim",
) -> SimResult:
    dt = cfg.loop.dt_s
    if cycle is None:
        d = plant_cfg.driver
        cycle = load_cycle(d.cycle, d.speed_scale, d.min_speed_mps)
    plant = Plant(plant_cfg, cfg.vehicle, dt, cycle)
    if t_veh_profile is not None:
        plant.driver = ProfileDriver(t_veh_profile, plant.driver)
    ctl = Controller(cfg)
    duration = cycle.duration_s if duration_s is None else duration_s
    n = int(round(duration / dt))
    db = RunDB(db_path) if db_path else None
    if db:
        db.set_meta("config_yaml", dump_yaml(cfg))
        db.set_meta("plant_yaml", dump_yaml(plant_cfg))
        db.set_meta("version", __version__)
        db.set_meta("started_utc", _dt.datetime.now(_dt.timezone.utc).isoformat())
        db.set_meta("mode", mode)
        db.set_meta("cycle", cycle.name)
        db.set_meta("dt_s", repr(dt))
        db.set_meta("seed", str(plant_cfg.seed))
        db.event(0.0, "info", "start", {"mode": mode, "steps": n, "cycle": cycle.name})
    w0, tm0, dp0 = plant.measure()
    ctl.reset(w0, tm0, dp0)
    period_us = dt * 1e6
    chunks: list[np.ndarray] = []
    rows: list[tuple] = []
    append = rows.append
    step_ctl = ctl.step
    measure = plant.measure
    step_plant = plant.step
    nan = math.nan
    wall0 = time.perf_counter()
    for k in range(n):
        w, tm, dp = measure()
        u = step_ctl(w, tm, dp)
        append((k, k * dt, w, ctl.w_v, tm, ctl.t_veh_hat, ctl.t_ff, ctl.u_ff, ctl.u_fb, u, dp, STATE_RUNNING, ctl.flags,
                period_us, nan, plant.shaft.w, plant.t_veh, plant.t_dyno, plant.driver.v_ref))
        step_plant(u)
        if len(rows) >= _BATCH:
            chunks.append(_flush(rows, db))
            rows = []
            append = rows.append
    if rows:
        chunks.append(_flush(rows, db))
    wall = time.perf_counter() - wall0
    arr = np.concatenate(chunks) if chunks else np.zeros((0, len(SAMPLE_COLUMNS)))
    samples = {c: arr[:, i] for i, c in enumerate(SAMPLE_COLUMNS)}
    m = metrics.compute(cfg, samples, dt)
    m["realtime_factor"] = (n * dt / wall) if wall > 0 else None
    m["wall_s"] = wall
    m["cycle"] = cycle.name
    m["db"] = str(db_path) if db_path else None
    if db:
        db.set_meta("outcome", "completed")
        db.set_meta("metrics_json", metrics_json(m))
        db.event(n * dt, "info", "stop", {"steps": n})
        db.close()
    return SimResult(metrics=m, samples=samples, db=str(db_path) if db_path else None)


class ProfileDriver:
    """Replaces the PI driver with a torque profile (verification procedures): demand(t, w, dt) = profile(t, w)."""

    __slots__ = ("profile", "cycle", "v_ref")

    def __init__(self, profile, driver):
        self.profile = profile
        self.cycle = driver.cycle
        self.v_ref = driver.v_ref

    def demand(self, t: float, w: float, dt: float) -> float:
        self.v_ref = self.cycle.speed_at(t)
        return self.profile(t, w)


def _flush(rows: list[tuple], db: RunDB | None) -> np.ndarray:
    if db:
        db.insert_samples(_nulls(rows))
        db.commit()
    return np.array(rows, dtype=float)


def _nulls(rows: list[tuple]):
    # NaN -> NULL (SQLite stores NaN as NULL already, but be explicit for compute_us)
    for r in rows:
        yield r[:14] + (None,) + r[15:]


def metrics_json(m: dict) -> str:
    import json

    return json.dumps(metrics.json_safe(m), sort_keys=True)
