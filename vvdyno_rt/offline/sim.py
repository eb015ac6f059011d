"""Offline closed-loop simulation: the daemon's tick (tick.py: supervisor + controller) against the plant model
in one process, no bus, as fast as the CPU allows.

PlantIO is the offline hardware behind the tick's read/write: it reads the plant's sensors into a Reading
(fresh, healthy -- unless the plant config injects a fault, e.g. faults.cell_silent_from_s) and steps the plant
with the command, as the emulated drive applies it (U while enabled, 0 otherwise). The supervisor runs exactly
as in the daemon: WAIT_SENSORS -> READY -> RUNNING on the (always-on) enable, its limits and faults, the safe
command outside RUNNING; a run database records its states and events.
Deterministic for a seed: the same config, plant config and seed give identical samples (no wall-clock
values are recorded; period_us is the nominal period and compute_us is NULL).
"""

from __future__ import annotations

import datetime as _dt
import gc
import itertools
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vvdyno_rt import __version__

from vvdyno_rt.reports import metrics
from vvdyno_rt.bus.catalogue import load_dbc
from vvdyno_rt.config import Config, PlantConfig, dump_yaml
from vvdyno_rt.control.core import Controller
from vvdyno_rt.cycles import Cycle, load_cycle
from vvdyno_rt.flags import State
from vvdyno_rt.plant.driver import ProfileDriver
from vvdyno_rt.plant.model import Plant
from vvdyno_rt.telemetry.rundb import SAMPLE_COLUMNS, RunDB
from vvdyno_rt.runtime.supervisor import Supervisor, drive_stale_limit_ms
from vvdyno_rt.runtime.tick import Reading, Tick

# rows flushed (to arrays, and the db) every 2048 ticks: the kept rows and their floats (~1 MB) stay in cache
# (measured on full UDDS: 113-122x vs 108-115x with 20000)
_BATCH = 2048


@dataclass
class SimResult:
    metrics: dict
    samples: dict[str, np.ndarray] = field(repr=False)
    db: str | None
    final_state: str = "RUNNING"
    fault: str = "NONE"
    events: list = field(default_factory=list, repr=False)


def default_db_path(kind: str = "sim", directory: str | Path = "runs") -> Path:
    """A new run database's path: <directory>/<kind>-<UTC stamp to the µs>.sqlite (one per start)."""
    stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%dT%H%M%S.%fZ")
    return Path(directory) / f"{kind}-{stamp}.sqlite"


class PlantIO:
    """The plant model as the tick's source and sink. hold: the plant stands still (its sensors read) until the
    first enabled command, so a procedure's time 0 is where the controller takes over (verify; the bus emulator's
    --hold does the same)."""

    def __init__(self, plant: Plant, dt: float, hold: bool = False):
        self.plant = plant
        self.dt = dt
        self.hold = hold
        self.r = Reading(enable=True)  # the operator's enable is on for the whole run (enable_seq None)
        f = plant.cfg.faults
        self.silent_from = f.cell_silent_from_s if f.cell_silent_from_s is not None else math.inf
        self.silent_to = self.silent_from + f.cell_silent_for_s
        self.t_last_cell = 0.0
        # the drive: silent (DRIVE_STALE) and fault bits (DYNO_FAULT) as injected; else its status is always new
        ds = f.drive_status_silent_from_s
        self.drive_silent_from = ds if ds is not None else math.inf
        self.drive_silent_to = self.drive_silent_from + f.drive_status_silent_for_s
        self.drive_fault_from = f.drive_fault_from_s if f.drive_fault_from_s is not None else math.inf
        self.drive_fault_to = self.drive_fault_from + f.drive_fault_for_s
        self.drive_fault_bits = f.drive_fault_bits
        self.t_last_drive = 0.0
        self.drive_faults_injected = ds is not None or f.drive_fault_from_s is not None

    def read(self, t_s: float) -> Reading:
        p, r = self.plant, self.r
        w, tm = p.meas
        r.dp = p.dp_meas if p.dp_sampled else p.actuator.dp  # p.measure(), inlined: it runs every tick
        if self.silent_from <= p.t < self.silent_to:  # the cell is silent: the newest sample ages
            r.cell_new = False
            r.sensor_age_s = t_s - self.t_last_cell
        else:
            r.w, r.t_meas = w, tm
            r.cell_new = True
            r.sensor_age_s = 0.0
            self.t_last_cell = t_s
        if self.drive_faults_injected:
            if self.drive_silent_from <= p.t < self.drive_silent_to:
                r.drive_age_s = t_s - self.t_last_drive
            else:
                r.drive_age_s = 0.0
                self.t_last_drive = t_s
                r.dyno_fault_bits = self.drive_fault_bits if self.drive_fault_from <= p.t < self.drive_fault_to else 0
        return r

    def write(self, u: float, enable: bool) -> None:
        if self.hold:
            if not enable:
                return
            self.hold = False
        self.plant.step(u if enable else 0.0)  # the drive drops to U = 0 when not enabled

    def truth(self) -> tuple[float, float, float, float, float]:
        p = self.plant
        return p.shaft.w, p.t_veh, p.t_dyno, p.driver.v_ref, p.shaft.w_dyno


def run(
    cfg: Config,
    plant_cfg: PlantConfig,
    *,
    duration_s: float | None = None,
    cycle: Cycle | None = None,
    db_path: str | Path | None = None,
    t_veh_profile=None,  # optional callable t -> T_veh demand replacing the driver (verification procedures)
    mode: str = "sim",
    hold: bool = False,
    controller=None,  # identify: a duck-typed Controller (reset/step/flags/last) in the tick instead of the real one
    progress=None,  # callable(simulated seconds so far), every few thousand ticks (a terminal's progress bar)
) -> SimResult:
    dt = cfg.loop.dt_s
    if cycle is None:
        d = plant_cfg.driver
        cycle = load_cycle(d.cycle, d.speed_scale, d.min_speed_mps)
    plant = Plant(plant_cfg, cfg.vehicle, dt, cycle)
    if t_veh_profile is not None:
        plant.driver = ProfileDriver(t_veh_profile, plant.driver)
    ctl = Controller.from_config(cfg) if controller is None else controller
    sn = cfg.controller.sensors
    io = PlantIO(plant, dt, hold=hold)
    drive_stale_s = math.inf  # the model's drive never falls silent, unless the plant config injects it
    if io.drive_faults_injected:
        st = cfg.can.drive.status  # our DynoStatus, or the drive profile's status message
        ds_msg = load_dbc(st.dbc or cfg.can.dbc).get_message_by_name(st.message)
        drive_stale_s = drive_stale_limit_ms(cfg.supervisor, ds_msg.cycle_time) / 1000.0
    sup = Supervisor(cfg.supervisor, dt, safe_u=cfg.controller.limits.safe_u, torque_sign=sn.torque_sign,
                     torque_offset_nm=sn.torque_offset_nm, drive_stale_s=drive_stale_s)
    tick = Tick(ctl, sup, cfg.controller.limits.safe_u)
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
    period_us = dt * 1e6
    chunks: list[np.ndarray] = []
    rows: list[tuple] = []
    events: list = []
    read, write, truth = io.read, io.write, io.truth
    update, sample = tick.update, tick.sample
    # no cyclic garbage is made per tick, but the rows kept (tuples) and the per-tick Step / Reading traffic make
    # the cyclic collector run and walk them over and over: off for the loop (measured: ~1.4 us of ~10 per tick)
    gc_on = gc.isenabled()
    gc.disable()
    wall0 = time.perf_counter()
    try:
        _loop(n, dt, period_us, read, write, truth, update, sample, tick, sup, db, rows, chunks, events, progress)
    finally:
        if gc_on:
            gc.enable()
    wall = time.perf_counter() - wall0
    arr = np.concatenate(chunks) if chunks else np.zeros((0, len(SAMPLE_COLUMNS)))
    samples = {c: arr[:, i] for i, c in enumerate(SAMPLE_COLUMNS)}
    # the metrics cover the RUNNING ticks (as report's and the daemon's): not the supervisor's start-up, nor a
    # latched fault's safe command
    keep = samples["state"] == int(State.RUNNING)
    m = metrics.compute(cfg, samples if keep.all() else {c: v[keep] for c, v in samples.items()}, dt,
                        j_shaft_true=plant_cfg.shaft.j_shaft_kgm2)
    m["steps"] = n  # every tick of the run; the metrics cover running_ticks of them
    m["running_ticks"] = int(keep.sum())
    m["realtime_factor"] = (n * dt / wall) if wall > 0 else None
    m["wall_s"] = wall
    m["cycle"] = cycle.name
    m["db"] = str(db_path) if db_path else None
    m["final_state"] = sup.state.name
    m["fault"] = sup.fault.name
    m["tare"] = sup.tare_summary()
    faults = [e for e in events if e[2] == "fault"]
    if faults:
        m["fault_t_s"] = faults[0][0]
        m["fault_detail"] = faults[0][3]
    outcome = "completed" if sup.fault.name == "NONE" else f"completed; fault {sup.fault.name} latched"
    if db:
        db.set_meta("outcome", outcome)
        db.set_meta("tare_json", m["tare"])
        db.set_meta("metrics_json", metrics_json(m))
        db.event(n * dt, "info", "stop", {"steps": n})
        db.close()
    return SimResult(metrics=m, samples=samples, db=str(db_path) if db_path else None,
                     final_state=sup.state.name, fault=sup.fault.name, events=events)


def _loop(n, dt, period_us, read, write, truth, update, sample, tick, sup, db, rows, chunks, events,  # noqa: ANN001
          progress=None) -> None:
    """The sim's ticks: read the plant, the tick, record, write the plant; rows flushed to chunks (and the db);
    progress(simulated seconds) after each flush."""
    nan = math.nan
    append = rows.append
    for k in range(n):
        t_s = k * dt
        u = update(t_s, read(t_s))
        append(sample(k, t_s, period_us, nan, 0, truth()))
        write(u, tick.running)
        if sup.events:
            events.extend(_drain(sup, db))
        if len(rows) >= _BATCH:
            chunks.append(_flush(rows, db))
            rows.clear()
            if progress is not None:
                progress((k + 1) * dt)
    if rows:
        chunks.append(_flush(rows, db))
        rows.clear()


def _drain(sup: Supervisor, db: RunDB | None) -> list:
    ev = sup.drain_events()
    if db:
        for e in ev:
            db.event(*e)
    return ev


def _flush(rows: list[tuple], db: RunDB | None) -> np.ndarray:
    if db:
        db.insert_samples(rows)  # NaN goes in as NULL (SQLite)
        db.commit()
    # the rows flattened through one iterator: half the cost of np.array on a list of (named) tuples
    return np.fromiter(itertools.chain.from_iterable(rows), float, count=len(rows) * len(SAMPLE_COLUMNS)).reshape(
        len(rows), len(SAMPLE_COLUMNS))


def running_from(samples: dict[str, np.ndarray]) -> int:
    """Index of the first RUNNING sample (len when none)."""
    idx = np.nonzero(samples["state"] == int(State.RUNNING))[0]
    return int(idx[0]) if len(idx) else len(samples["state"])


def metrics_json(m: dict) -> str:
    import json

    return json.dumps(metrics.json_safe(m), sort_keys=True)
