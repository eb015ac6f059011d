"""Export a run database's samples to CSV or ASAM MDF 4 (MF4).

CSV: one header row of the column names (they carry their units: t_s, w_rad_s, t_meas_nm ...), one row per
sample, NULL as an empty field, floats at full precision (repr, so the numbers round-trip exactly); the
`meta` table (and the units and events) in a sidecar `<file>.meta.json`.
Units (--units): si (as stored: rad/s, Pa, m/s), engineering (rpm, bar, km/h) or engineering-us (rpm, psi, mph);
N*m, s and the unitless U stay. A converted column is renamed for its unit (w_rad_s -> w_rpm, dp_pa -> dp_bar).
MF4 (asammdf, an optional extra: pip install 'vvdyno-rt[mf4]'): one channel group, the master channel t_s,
one channel per other samples column with its unit; the meta JSON embedded as an attachment and in the
header comment.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np

from vvdyno_rt.flags import State, describe_flags
from vvdyno_rt.telemetry.rundb import SAMPLE_COLUMNS, read_events, read_meta, read_samples
from vvdyno_rt.units import MPH_MPS, PSI_PA, RPM_RAD_S

INT_COLUMNS = ("tick", "state", "flags")
_SUFFIX_UNITS = (("_rad_s", "rad/s"), ("_mps", "m/s"), ("_nm", "N*m"), ("_pa", "Pa"), ("_us", "us"), ("_s", "s"))
_UNITS = {"u_ff": "1", "u_fb": "1", "u": "1", "tick": "", "state": "", "flags": ""}
_STATES = "supervisor state (" + ", ".join(f"{int(st)} {st.name}" for st in State) + ")"
_COMMENTS = {
    "tick": "control tick number", "t_s": "time since the run's start", "w_rad_s": "shaft speed (measured)",
    "w_v_rad_s": "virtual-vehicle speed", "t_meas_nm": "torque cell (raw)", "t_veh_hat_nm": "observer's vehicle torque",
    "t_ff_nm": "feedforward torque (eq. 15)", "u_ff": "feedforward displacement command", "u_fb": "feedback command",
    "u": "displacement command sent", "dp_pa": "supply pressure (measured)", "state": _STATES,
    "flags": describe_flags(), "period_us": "loop period",
    "compute_us": "compute time of the tick", "w_true_rad_s": "emulator truth: shaft speed (vehicle side)",
    "t_veh_true_nm": "emulator truth: vehicle torque", "t_dyno_true_nm": "emulator truth: dyno torque",
    "v_cycle_mps": "cycle speed (scaled trace)",
    "w_dyno_true_rad_s": "emulator truth: shaft speed at the dyno's flange (= vehicle side on a rigid shaft)",
}


# unit system -> {stored suffix: (new suffix, unit, SI value per new unit)}: x_new = x_si / factor
UNIT_SYSTEMS: dict[str, dict[str, tuple[str, str, float]]] = {
    "si": {},
    "engineering": {"_rad_s": ("_rpm", "rpm", RPM_RAD_S), "_pa": ("_bar", "bar", 1e5), "_mps": ("_kmh", "km/h", 1 / 3.6)},
    "engineering-us": {"_rad_s": ("_rpm", "rpm", RPM_RAD_S), "_pa": ("_psi", "psi", PSI_PA),
                       "_mps": ("_mph", "mph", MPH_MPS)},
}


class ExportError(Exception):
    """The export cannot be made (missing file, empty run, missing asammdf)."""


def unit_of(column: str) -> str:
    if column in _UNITS:
        return _UNITS[column]
    for suffix, unit in _SUFFIX_UNITS:
        if column.endswith(suffix):
            return unit
    return ""


def unit_system(units: str) -> dict[str, tuple[str, str, float]]:
    """The conversion table of a unit system; ExportError naming --units when there is none."""
    try:
        return UNIT_SYSTEMS[units]
    except KeyError:
        raise ExportError(f"--units {units!r}: expected one of {', '.join(UNIT_SYSTEMS)}") from None


def converted(column: str, units: str = "si") -> tuple[str, str, float]:
    """(exported name, unit, SI per unit) of a samples column in a unit system."""
    table = unit_system(units)
    for suffix, (new, unit, factor) in table.items():
        if column.endswith(suffix):
            return column[: -len(suffix)] + new, unit, factor
    return column, unit_of(column), 1.0


def _columns(s: dict[str, np.ndarray], units: str) -> list[tuple[str, str, str, np.ndarray]]:
    """(stored name, exported name, unit, values) per column, converted to the unit system."""
    out = []
    for c in SAMPLE_COLUMNS:
        name, unit, factor = converted(c, units)
        out.append((c, name, unit, s[c] / factor if factor != 1.0 else s[c]))
    return out


def _load(db: str | Path) -> tuple[dict, dict[str, np.ndarray], list]:
    p = Path(db)
    if not p.is_file():
        raise ExportError(f"{p}: no such run database")
    try:
        return read_meta(p), read_samples(p), read_events(p)
    except Exception as e:
        raise ExportError(f"{p}: not a vvdyno-rt run database ({e})") from None


def sidecar(meta: dict, events: list, db: str | Path, units: str = "si") -> dict:
    cols = [converted(c, units) for c in SAMPLE_COLUMNS]
    return {"source": str(db), "unit_system": units, "columns": [n for n, _, _ in cols],
            "units": {n: u for n, u, _ in cols}, "stored_as": dict(zip((n for n, _, _ in cols), SAMPLE_COLUMNS)),
            "meta": meta, "events": [{"t_s": t, "level": lv, "event": ev, "detail": d} for t, lv, ev, d in events]}


def default_out(db: str | Path, fmt: str) -> Path:
    p = Path(db)
    return p.with_suffix(".csv" if fmt == "csv" else ".mf4")


def to_csv(db: str | Path, out: str | Path | None = None, units: str = "si") -> dict:
    unit_system(units)  # a bad unit system fails before anything is read or written
    meta, s, events = _load(db)
    out = Path(out) if out else default_out(db, "csv")
    out.parent.mkdir(parents=True, exist_ok=True)
    n = len(s["t_s"])
    table = _columns(s, units)
    cols = [x for _, _, _, x in table]
    is_int = [c in INT_COLUMNS for c in SAMPLE_COLUMNS]
    with out.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow([name for _, name, _, _ in table])
        for i in range(n):
            w.writerow(["" if not math.isfinite(v := float(col[i])) else (str(int(v)) if ii else repr(v))
                        for col, ii in zip(cols, is_int)])
    side = out.with_name(out.name + ".meta.json") if out.suffix != ".csv" else out.with_suffix(".meta.json")
    side.write_text(json.dumps(sidecar(meta, events, db, units), indent=2, sort_keys=True, default=str) + "\n")
    return {"out": str(out), "meta": str(side), "rows": n, "columns": len(SAMPLE_COLUMNS), "units": units}


def read_csv(path: str | Path) -> dict[str, np.ndarray]:
    """Read an exported CSV back into a samples dict (empty -> nan)."""
    with Path(path).open(newline="") as fh:
        r = csv.reader(fh)
        header = next(r)
        rows = [[float(x) if x != "" else math.nan for x in row] for row in r]
    arr = np.array(rows, dtype=float) if rows else np.zeros((0, len(header)))
    return {c: arr[:, i] for i, c in enumerate(header)}


def to_mf4(db: str | Path, out: str | Path | None = None, units: str = "si") -> dict:
    unit_system(units)
    try:
        from asammdf import MDF, Signal
    except ImportError:
        raise ExportError("MF4 export needs asammdf, which is not installed: pip install 'vvdyno-rt[mf4]' "
                          "(or pip install asammdf)") from None
    meta, s, events = _load(db)
    n = len(s["t_s"])
    if n == 0:
        raise ExportError(f"{db}: the run has no samples")
    out = Path(out) if out else default_out(db, "mf4")
    out.parent.mkdir(parents=True, exist_ok=True)
    t = np.ascontiguousarray(s["t_s"], dtype=np.float64)
    signals = []
    for c, name, unit, x in _columns(s, units):
        if c == "t_s":
            continue
        if c in INT_COLUMNS:
            x = np.nan_to_num(x, nan=-1).astype(np.int64)
        signals.append(Signal(samples=np.ascontiguousarray(x), timestamps=t, name=name, unit=unit,
                              comment=_COMMENTS.get(c, ""), master_metadata=("t_s", 1)))
    side = sidecar(meta, events, db, units)
    text = json.dumps(side, sort_keys=True, default=str)
    mdf = MDF(version="4.10")
    try:
        ident = "".join(f", {k} {meta[k]}" for k in ("test_id", "operator", "vehicle_id") if meta.get(k))
        mdf.header.comment = (f"vvdyno-rt run {Path(db).name}, mode {meta.get('mode', '?')}, "
                              f"version {meta.get('version', '?')}{ident}; meta in the attachment meta.json")
        mdf.append(signals, acq_name="samples", comment="vvdyno-rt samples (one row per control tick)")
        mdf.attach(text.encode(), file_name="meta.json", comment="run database meta, units and events",
                   mime="application/json", embedded=True)
        mdf.save(out, overwrite=True)
    finally:
        mdf.close()
    return {"out": str(out), "rows": n, "channels": len(signals), "master": "t_s", "units": units}


def read_mf4(path: str | Path, units: str = "si") -> dict[str, np.ndarray]:
    """Read an exported MF4 back into a samples dict (t_s from the master channel), by the exported names."""
    from asammdf import MDF

    with MDF(str(path)) as mdf:
        out: dict[str, np.ndarray] = {}
        for c in SAMPLE_COLUMNS:
            if c == "t_s":
                continue
            c = converted(c, units)[0]
            sig = mdf.get(c)
            out[c] = np.asarray(sig.samples)
            out.setdefault("t_s", np.asarray(sig.timestamps))
    return out
