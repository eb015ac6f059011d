"""Drive cycles: the shipped EPA/UN traces (1 Hz, m/s) or a user CSV, scaled and floored like the paper's UDDS.

A CSV has a header row with `time_s,speed_mps` (or `time_s,speed_mph` / `time_s,speed_kmh`), strictly
increasing times from 0 to MAX_CYCLE_S at least MIN_CYCLE_STEP_S apart, and non-negative finite speeds. Errors name
the file and the line.
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from vvdyno_rt.config.loader import ConfigError, short_value
from vvdyno_rt.units import MPH_MPS

SHIPPED = {"udds": "udds.csv", "hwfet": "hwfet.csv", "us06": "us06.csv", "wltc3": "wltc3.csv"}
_UNITS = {"speed_mps": 1.0, "speed_mph": MPH_MPS, "speed_kmh": 1 / 3.6}


@dataclass(frozen=True)
class Cycle:
    name: str
    t: tuple[float, ...]
    v: tuple[float, ...]  # m/s, after scale and floor
    uniform: bool = False  # 1 Hz from t = 0: direct indexing

    def __post_init__(self) -> None:
        t = self.t
        object.__setattr__(self, "uniform", len(t) > 1 and all(t[i] == float(i) for i in range(len(t))))

    @property
    def duration_s(self) -> float:
        return self.t[-1]

    def speed_at(self, t: float) -> float:
        """Linear interpolation; held at the ends."""
        ts = self.t
        if t <= ts[0]:
            return self.v[0]
        if t >= ts[-1]:
            return self.v[-1]
        # 1 Hz traces: direct index; general traces: bisect
        v = self.v
        if self.uniform:
            i = int(t)
            return v[i] + (v[i + 1] - v[i]) * (t - i)
        i = _bisect(ts, t)
        t0, t1 = ts[i], ts[i + 1]
        return v[i] + (v[i + 1] - v[i]) * (t - t0) / (t1 - t0)


def _bisect(ts: tuple[float, ...], t: float) -> int:
    lo, hi = 0, len(ts) - 1
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if ts[mid] <= t:
            lo = mid
        else:
            hi = mid
    return lo


#: a cycle file larger than this is refused (the shipped ones are < 40 kB; 1 Hz for 10 days is ~ 10 MB)
MAX_CYCLE_BYTES = 16 * 1024 * 1024
MAX_CYCLE_S = 86_400.0  # a trace longer than a day is not a drive cycle (a time in ms or ns by mistake)
MIN_CYCLE_STEP_S = 1e-3  # rows closer than one loop period (1 kHz) cannot be followed: a unit mistake


def read_csv(path: str | Path) -> tuple[list[float], list[float]]:
    p = Path(path)
    try:
        with p.open("rb") as fh:
            data = fh.read(MAX_CYCLE_BYTES + 1)
    except OSError as e:
        raise ConfigError(f"{p}: cannot read cycle file: {e.strerror or e}") from None
    if len(data) > MAX_CYCLE_BYTES:
        raise ConfigError(f"{p}: cycle file larger than {MAX_CYCLE_BYTES // (1024 * 1024)} MiB")
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise ConfigError(f"{p}: not a UTF-8 text CSV (byte 0x{data[e.start]:02x} at offset {e.start})") from None
    if "\x00" in text:
        off = data.index(b"\x00")
        raise ConfigError(f"{p}: not a text CSV (NUL byte at offset {off})")
    reader = csv.reader(io.StringIO(text, newline=""))
    try:
        ts, vs = _rows(p, reader)
    except csv.Error as e:
        raise ConfigError(f"{p}:{reader.line_num}: malformed CSV: {short_value(str(e))}") from None
    if len(ts) < 2:
        raise ConfigError(f"{p}: a cycle needs at least 2 rows, got {len(ts)}")
    return ts, vs


def _rows(p: Path, reader) -> tuple[list[float], list[float]]:
    header = next(reader, None)
    if header is None:
        raise ConfigError(f"{p}:1: empty cycle file (expected a header `time_s,speed_mps`)")
    header = [h.strip() for h in header]
    if len(header) < 2 or header[0] != "time_s" or header[1] not in _UNITS:
        raise ConfigError(f"{p}:1: expected header `time_s,speed_mps` (or speed_mph / speed_kmh), "
                          f"got {short_value(','.join(header))!r}")
    factor = _UNITS[header[1]]
    ts: list[float] = []
    vs: list[float] = []
    for row in reader:
        line = reader.line_num
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) < 2:
            raise ConfigError(f"{p}:{line}: expected 2 columns (time_s, {header[1]}), got {len(row)}")
        try:
            t, v = float(row[0]), float(row[1])
        except ValueError:
            raise ConfigError(f"{p}:{line}: expected numbers, got {short_value(row[0])!r}, {short_value(row[1])!r}") from None
        if not (math.isfinite(t) and math.isfinite(v)):
            raise ConfigError(f"{p}:{line}: time and speed must be finite")
        if v < 0:
            raise ConfigError(f"{p}:{line}: speed must be >= 0, got {v}")
        if v * factor > 100.0:
            raise ConfigError(f"{p}:{line}: speed {v:g} {header[1][6:]} is beyond any drive cycle (expected ≤ 100 m/s)")
        if not 0.0 <= t <= MAX_CYCLE_S:
            raise ConfigError(f"{p}:{line}: time {t:g} s is outside a drive cycle (expected 0 to {MAX_CYCLE_S:g} s; "
                              "time_s is in seconds)")
        if ts and t <= ts[-1]:
            raise ConfigError(f"{p}:{line}: time must increase strictly ({t} after {ts[-1]})")
        if ts and t - ts[-1] < MIN_CYCLE_STEP_S:
            raise ConfigError(f"{p}:{line}: time step {t - ts[-1]:.3g} s after {ts[-1]:g} s is below one loop period "
                              f"(expected ≥ {MIN_CYCLE_STEP_S:g} s; time_s is in seconds)")
        ts.append(t)
        vs.append(v * factor)
    return ts, vs


def load_cycle(name_or_path: str, speed_scale: float = 1.0, min_speed_mps: float = 0.0) -> Cycle:
    key = name_or_path.lower()
    if key in SHIPPED:
        ref = resources.files("vvdyno_rt.cycles") / "data" / SHIPPED[key]
        with resources.as_file(ref) as fp:
            ts, vs = read_csv(fp)
        name = key
    elif name_or_path.endswith(".csv") or "/" in name_or_path or Path(name_or_path).exists():
        ts, vs = read_csv(name_or_path)
        name = str(name_or_path)
    else:
        raise ConfigError(f"unknown cycle {name_or_path!r}: expected one of {', '.join(SHIPPED)} or a CSV file path")
    v = tuple(max(x * speed_scale, min_speed_mps) for x in vs)
    t0 = ts[0]
    return Cycle(name=name, t=tuple(x - t0 for x in ts), v=v)
