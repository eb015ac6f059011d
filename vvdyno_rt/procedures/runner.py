"""What every procedure runs on: a vehicle-torque profile as data (Profile), the segment runner (in this process:
OfflineRunner; over the bus: procedures/bus_runner.py), the recorder of a procedure's run database (Recorder), and
helpers on traces. verify, identify and the emulator's --profile use them."""

from __future__ import annotations

import datetime as _dt
import json
import math
from bisect import bisect_right
from dataclasses import asdict, dataclass
from typing import Protocol
from pathlib import Path

import numpy as np

from vvdyno_rt import __version__

from vvdyno_rt.offline import sim
from vvdyno_rt.config import Config, PlantConfig, dump_yaml
from vvdyno_rt.cycles import Cycle
from vvdyno_rt.telemetry.rundb import SAMPLE_COLUMNS, RunDB
from vvdyno_rt.units import MPH_MPS

class VerifyError(ValueError):
    """The procedure cannot be run with this configuration (exit 2 at the CLI)."""


# --------------------------------------------------------------------------------------------------
# Running and recording
# --------------------------------------------------------------------------------------------------
def const_cycle(v_mps: float, duration_s: float) -> Cycle:
    """A constant-speed trace: the sim starts the shaft at the cycle's speed at t = 0 (bumpless start)."""
    return Cycle(name=f"constant {v_mps / MPH_MPS:.1f} mph", t=(0.0, float(duration_s) + 1.0), v=(v_mps, v_mps))


def plant_variant(pc: PlantConfig, *, seed: int | None = None, torque_limit_nm: float | None = None,
               time_constant_s: float | None = None) -> PlantConfig:
    p = pc.model_copy(deep=True)
    if seed is not None:
        p.seed = seed
    if torque_limit_nm is not None:
        p.powertrain.torque_limit_nm = torque_limit_nm
    if time_constant_s is not None:
        p.powertrain.time_constant_s = time_constant_s
    return p


@dataclass(frozen=True)
class Profile:
    """The vehicle torque of a procedure, T_veh(t) [N m] at the shaft, as data (so it can go to an emulator
    process as JSON): "const" level; "ramp" 0 -> level along a raised cosine over ramp_s; "step" level, plus
    step for t_on <= t < t_off; "table" values[i] from times[i] on (a staircase: identify's vehicle torque steps;
    values[0] before times[0])."""

    kind: str
    level: float = 0.0
    ramp_s: float = 0.0
    step: float = 0.0
    t_on: float = 0.0
    t_off: float = 0.0
    times: tuple[float, ...] = ()
    values: tuple[float, ...] = ()

    def __call__(self, t: float, w: float = 0.0) -> float:
        if self.kind == "table":
            return self.values[max(0, bisect_right(self.times, t) - 1)]
        if self.kind == "ramp" and self.ramp_s > 0 and t < self.ramp_s:
            return self.level * 0.5 * (1.0 - math.cos(math.pi * t / self.ramp_s))
        if self.kind == "step" and self.t_on <= t < self.t_off:
            return self.level + self.step
        return self.level

    def to_json(self) -> str:
        d = asdict(self)
        if self.kind != "table":
            d.pop("times"), d.pop("values")
        return json.dumps(d)

    @classmethod
    def from_json(cls, text: str) -> Profile:
        try:
            d = json.loads(text)
        except json.JSONDecodeError as e:
            raise ValueError(f"a T_veh profile is JSON: {e}") from None
        if not isinstance(d, dict) or d.get("kind") not in ("const", "ramp", "step", "table"):
            raise ValueError(f"a T_veh profile is a JSON object with kind const, ramp, step or table, got {text[:200]!r}")
        known = {"kind", "level", "ramp_s", "step", "t_on", "t_off", "times", "values"}
        extra = sorted(set(d) - known)
        if extra:
            raise ValueError(f"a T_veh profile has no field {', '.join(extra)} (known: {', '.join(sorted(known))})")
        for k in known - {"kind", "times", "values"}:
            if k in d and not (isinstance(d[k], (int, float)) and not isinstance(d[k], bool) and math.isfinite(d[k])):
                raise ValueError(f"T_veh profile field {k}: expected a finite number, got {d[k]!r}")
        if d["kind"] == "table":
            ts, vs = d.get("times"), d.get("values")
            ok = (isinstance(ts, list) and isinstance(vs, list) and 0 < len(ts) == len(vs)
                  and all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in ts + vs)
                  and all(b > a for a, b in zip(ts, ts[1:])))
            if not ok:
                raise ValueError("T_veh profile kind table: times and values are equally long non-empty lists of "
                                 "finite numbers, times strictly increasing")
            d["times"], d["values"] = tuple(float(x) for x in ts), tuple(float(x) for x in vs)
        elif "times" in d or "values" in d:
            raise ValueError(f"T_veh profile kind {d['kind']}: times / values are for kind table")
        return cls(**d)


class Runner(Protocol):
    """Runs one segment of a procedure: from v0, `duration_s` of closed loop under `profile`; returns the
    samples (rundb.SAMPLE_COLUMNS, the truth columns filled), t_s = 0 where the profile starts."""

    name: str

    def segment(self, cfg: Config, pc: PlantConfig, v0_mps: float, duration_s: float, profile: Profile,
                mode: str) -> dict[str, np.ndarray]: ...


class OfflineRunner:
    """Runs a procedure's segment in this process: the controller and the emulator in lockstep (sim.run)."""

    name = "offline"

    def segment(self, cfg: Config, pc: PlantConfig, v0_mps: float, duration_s: float, profile: Profile,
                mode: str) -> dict[str, np.ndarray]:
        # the daemon's tick, supervisor included: the plant holds still until the supervisor is RUNNING (fresh
        # sensors, the enable), the segment's time 0 is that first enabled command -- as over the bus
        n = int(round(duration_s / cfg.loop.dt_s))
        lead_s = 0.1  # WAIT_SENSORS -> READY -> RUNNING takes a dozen ticks
        cycle = const_cycle(v0_mps, duration_s + lead_s)
        res = sim.run(cfg, pc, duration_s=duration_s + lead_s, cycle=cycle, t_veh_profile=profile, mode=mode, hold=True)
        if res.fault != "NONE":
            t, _, _, e = next(ev for ev in res.events if ev[2] == "fault")
            raise VerifyError(f"offline, segment {mode}: the supervisor faulted ({res.fault}, {e}) at t = {t:.3f} s")
        i0 = sim.running_from(res.samples)
        out = {k: v[i0:i0 + n] for k, v in res.samples.items()}
        out["t_s"] = out["t_s"] - out["t_s"][0]
        return out


OFFLINE = OfflineRunner()



def crossing(t: np.ndarray, v: np.ndarray, level: float, rising: bool, start: int = 0) -> tuple[float, int]:
    """(interpolated time, index after) of the first crossing of `level` from index `start`; (nan, -1) if none."""
    x = v[start:] - level
    idx = np.nonzero(x >= 0)[0] if rising else np.nonzero(x <= 0)[0]
    if len(idx) == 0:
        return math.nan, -1
    i = int(idx[0]) + start
    if i == 0:
        return float(t[0]), 0
    x0, x1 = v[i - 1] - level, v[i] - level
    f = x0 / (x0 - x1) if x1 != x0 else 1.0
    return float(t[i - 1] + f * (t[i] - t[i - 1])), i


class Recorder:
    """One run database per invocation: the procedure's runs concatenated (ticks renumbered, t_s continuous),
    `segments_json` with each run's tick range and label, `verify_json` with the full result at the end."""

    def __init__(self, db_path: str | Path | None, kind: str, cfg: Config, pc: PlantConfig):
        self.db = RunDB(db_path) if db_path else None
        self.segments: list[dict] = []
        self.tick = 0
        self.t = 0.0
        if self.db:
            self.db.set_meta("config_yaml", dump_yaml(cfg))
            self.db.set_meta("plant_yaml", dump_yaml(pc))
            self.db.set_meta("version", __version__)
            self.db.set_meta("started_utc", _dt.datetime.now(_dt.timezone.utc).isoformat())
            self.db.set_meta("mode", f"verify-{kind}")
            self.db.set_meta("dt_s", repr(cfg.loop.dt_s))

    def add(self, label: str, s: dict[str, np.ndarray], detail: dict, dt: float) -> None:
        n = len(s["t_s"])
        seg = {"label": label, "tick0": self.tick, "tick1": self.tick + n, "t0_s": self.t, **detail}
        self.segments.append(seg)
        if self.db and n:
            cols = [s[c].copy() for c in SAMPLE_COLUMNS]
            cols[SAMPLE_COLUMNS.index("tick")] = np.arange(self.tick, self.tick + n, dtype=float)
            cols[SAMPLE_COLUMNS.index("t_s")] = self.t + s["t_s"]
            ints = {SAMPLE_COLUMNS.index(c) for c in ("tick", "state", "flags")}
            rows = (tuple(int(v) if j in ints else (None if v != v else float(v)) for j, v in enumerate(r))
                    for r in zip(*(c.tolist() for c in cols)))
            self.db.insert_samples(rows)
            self.db.event(self.t, "info", "segment", seg)
            self.db.commit()
        self.tick += n
        self.t += n * dt

    def finish(self, result: dict) -> None:
        if not self.db:
            return
        self.db.set_meta("segments_json", json.dumps(self.segments, default=float))
        self.db.set_meta("verify_json", json.dumps(result, default=float))
        self.db.set_meta("outcome", "pass" if result.get("pass") else "fail")
        self.db.close()
        self.db = None
