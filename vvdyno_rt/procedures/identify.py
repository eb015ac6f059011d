"""Commissioning: identify the rig's physical model (docs/physics.md#sign-conventions) from an excitation run through the supervised tick.

    excitation  the controller's place in the tick (sim.run(controller=...)) is taken by `Excitation`, a duck-typed
                Controller whose step returns U = hold(w_set) + kp (w_set - w) - c T_meas / K + A prbs(t): a PRBS
                of amplitude A on a weak speed loop around a staircase of set speeds; a speed guard pushes U back
                when w leaves [w_lo, w_hi] (w_hi below the supervisor's overspeed). The supervisor, its limits
                and faults run unchanged (a fault aborts the identification; the command is then the safe one).
    segments    "passive": the vehicle side passive (T_veh = 0); "vehicle": the vehicle applies torque steps
                (any torque: only the cell's reading enters the fit).
    fit         scipy.optimize.least_squares on the measured signals only (U as commanded, w and T_meas from the
                cell, dP from DynoStatus), output error on w over 2 s windows (each window starts at the measured
                speed), and, passive, the cell's torque:
                  dD/dt = a (U - D),  T_dyno = -b w + K_q (dP/dP_nom) D,  K_q = K_pump (D w < 0) or K_motor
                  passive  (J_dyno + J_trans) dw/dt = T_dyno,   T_meas = -(J_trans/J_shaft) T_dyno
                  vehicle  J_dyno dw/dt = T_meas + T_dyno      (the dyno side of the cell, whatever T_veh is)

Identifiability: with T_veh = 0 the cell reads T_meas = -(J_trans/J_shaft) T_dyno = -J_trans dw/dt, so the
passive data give a, K/J_shaft, b/J_shaft and J_trans, never K and J apart (scaling K, b and J_dyno together
leaves w and T_meas unchanged). The torque cell separates them only when a torque other than the dyno's acts:
the vehicle segment (J_dyno dw/dt = T_meas + T_dyno with T_meas an independent input). Without it (vehicle
torque 0) the scale comes from rig.j_dyno_kgm2 (stated in the result as assumed, not identified).

The controller's eq.-12-form model follows from the physical one (eq. 10): k = a K / J_shaft, p1 = a,
p2 = b / J_shaft, K = the mean of the two quadrants (the adaptive gain learns their split).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from typing import Annotated, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from vvdyno_rt.config import Config, PlantConfig
from vvdyno_rt.control.core import Step
from vvdyno_rt.flags import FLAG_NO_NEW_CELL, State
from vvdyno_rt.units import RPM_RAD_S
from vvdyno_rt.procedures.runner import Profile


class IdentifyError(ValueError):
    """The identification cannot run or did not converge (exit 2 / 1 at the CLI). field: the plan's parameter at
    fault, when it is one."""

    def __init__(self, msg: str, field: str | None = None):
        super().__init__(msg)
        self.field = field


PARAMS = ("k_pump_nm_per_u", "k_motor_nm_per_u", "a_rad_s", "damping_nms_per_rad", "j_dyno_kgm2", "j_trans_kgm2")


# --------------------------------------------------------------------------------------------------
# Excitation design
# --------------------------------------------------------------------------------------------------
def prbs(n: int, dt: float, hold_min_s: float, hold_max_s: float, rng: np.random.Generator) -> np.ndarray:
    """A random binary sequence of +-1, n samples, each level held a uniform random time in [hold_min, hold_max]
    (broadband from ~1/hold_max to ~1/hold_min rad/s: the swashplate pole and the mechanical one)."""
    out = np.empty(n)
    i, level = 0, 1.0
    while i < n:
        m = max(1, int(round(rng.uniform(hold_min_s, hold_max_s) / dt)))
        out[i:i + m] = level
        level = -level
        i += m
    return out


BUS_LOSS_SCALE = 3.0  # over a bus: residuals beyond 3 x their group's rms count linearly (soft L1), not squared
MAX_SEGMENT_S = 3600.0  # an excitation segment (a plan from a file is bounded before anything is allocated)


@dataclass
class SegmentPlan:
    kind: str  # "passive" | "vehicle"
    duration_s: float
    set_speeds_rad_s: list[float]  # staircase, equal time each
    seed: int
    vehicle_torque_nm: float = 0.0


@dataclass
class Plan:
    segments: list[SegmentPlan]
    amplitude_u: float
    w_lo: float
    w_hi: float
    kp_u_per_rad_s: float
    torque_comp: float  # share of -T_meas / K fed forward (holds the speed against the vehicle's torque)
    hold_min_s: float = 0.02
    hold_max_s: float = 0.6

    def to_json(self) -> str:
        """The plan exactly (SI units), for the daemon's --excitation (identify over the bus)."""
        d = {k: v for k, v in self.__dict__.items() if k != "segments"}
        d["segments"] = [dict(s.__dict__) for s in self.segments]
        return json.dumps(d)

    @classmethod
    def from_json(cls, text: str) -> "Plan":
        """The inverse of to_json, validated (pydantic, strict: no strings for numbers, no NaN, no unknown keys);
        a malformed plan is an IdentifyError naming the field."""
        from pydantic import ValidationError

        try:
            d = json.loads(text)
        except json.JSONDecodeError as e:
            raise IdentifyError(f"an excitation plan is JSON (vvdyno-rt identify writes it): {e}") from None
        try:
            m = _PlanIn.model_validate(d)
        except ValidationError as e:
            err = e.errors()[0]
            loc = ".".join(str(x) for x in err["loc"])
            field = next((str(x) for x in reversed(err["loc"]) if isinstance(x, str)), None)
            got = "" if err["type"] == "missing" else f" (got {err.get('input')!r:.100})"
            raise IdentifyError(f"excitation plan {loc or '(top level)'}: {err['msg']}{got}", field=field) from None
        if not (m.w_lo < m.w_hi and m.hold_min_s <= m.hold_max_s):
            raise IdentifyError("excitation plan: expected w_lo < w_hi and hold_min_s <= hold_max_s")
        segs = [SegmentPlan(sg.kind, sg.duration_s, list(sg.set_speeds_rad_s), sg.seed, sg.vehicle_torque_nm)
                for sg in m.segments]
        return cls(segs, **m.model_dump(exclude={"segments"}))

    def as_dict(self) -> dict:
        return {"segments": [s.__dict__ for s in self.segments], "amplitude_u": self.amplitude_u,
                "speed_band_rpm": [self.w_lo / RPM_RAD_S, self.w_hi / RPM_RAD_S],
                "kp_u_per_rad_s": self.kp_u_per_rad_s, "torque_comp": self.torque_comp,
                "prbs_hold_s": [self.hold_min_s, self.hold_max_s]}


_Num = Annotated[float, Field(allow_inf_nan=False)]


class _SegmentIn(BaseModel):
    """A segment of a plan file (Plan.from_json)."""

    model_config = ConfigDict(extra="forbid", strict=True)
    kind: Literal["passive", "vehicle"]
    duration_s: Annotated[float, Field(ge=1.0, le=MAX_SEGMENT_S, allow_inf_nan=False)]
    set_speeds_rad_s: Annotated[list[Annotated[float, Field(ge=0.0, allow_inf_nan=False)]],
                                Field(min_length=1, max_length=100)]
    seed: Annotated[int, Field(ge=0)]
    vehicle_torque_nm: _Num


class _PlanIn(BaseModel):
    """A plan file (Plan.from_json); limits against a config: check_plan."""

    model_config = ConfigDict(extra="forbid", strict=True)
    segments: Annotated[list[_SegmentIn], Field(min_length=1)]
    amplitude_u: Annotated[float, Field(gt=0.0, allow_inf_nan=False)]
    w_lo: Annotated[float, Field(ge=0.0, allow_inf_nan=False)]
    w_hi: _Num
    kp_u_per_rad_s: _Num
    torque_comp: _Num
    hold_min_s: Annotated[float, Field(gt=0.0, allow_inf_nan=False)]
    hold_max_s: _Num


def plan(cfg: Config, *, max_rpm: float = 2000.0, amplitude_u: float = 0.15, passive_s: float = 30.0,
         vehicle_s: float = 30.0, vehicle_torque_nm: float = 20.0, seed: int = 1) -> Plan:
    """The default excitation: a passive segment and (vehicle_torque_nm > 0) a vehicle-torque one, each over set
    speeds at 40 / 70 / 100 % of the top speed min(max_rpm, 0.75 x overspeed)."""
    lim = cfg.controller.limits
    over = cfg.supervisor.overspeed_rpm
    for name, v, ok in (("max_rpm", max_rpm, max_rpm > 0 and math.isfinite(max_rpm)),
                        ("amplitude_u", amplitude_u, 0 < amplitude_u <= 0.5 * min(lim.u_max, -lim.u_min)
                         if lim.u_min < 0 < lim.u_max else False),
                        ("passive_s", passive_s, 5 <= passive_s <= MAX_SEGMENT_S),
                        ("vehicle_s", vehicle_s, 5 <= vehicle_s <= MAX_SEGMENT_S),
                        ("vehicle_torque_nm", vehicle_torque_nm, 0 <= vehicle_torque_nm <= 1000)):
        if not ok:
            why = {"amplitude_u": f"in (0, half the command range]; controller.limits u_min {lim.u_min:g} / u_max "
                                  f"{lim.u_max:g} (identify needs an over-centre unit, u_min < 0 < u_max)",
                   "passive_s": f"5 to {MAX_SEGMENT_S:g} s", "vehicle_s": f"5 to {MAX_SEGMENT_S:g} s", "max_rpm": "> 0",
                   "vehicle_torque_nm": "in [0, 1000] N m"}[name]
            raise IdentifyError(f"{name} = {v!r}: expected {why}", field=name)
    top = min(max_rpm, 0.75 * over) * RPM_RAD_S  # the guard band (1.15 x top) stays below 0.87 x overspeed
    rig = cfg.rig
    k, j = rig.k_nm_per_u, rig.j_shaft_kgm2
    speeds = [0.4 * top, 0.7 * top, top]
    segs = [SegmentPlan("passive", passive_s, speeds, seed)]
    if vehicle_torque_nm > 0:
        segs.append(SegmentPlan("vehicle", vehicle_s, speeds[::-1], seed + 1, vehicle_torque_nm))
    return Plan(segs, amplitude_u, w_lo=0.2 * top, w_hi=1.15 * top, kp_u_per_rad_s=2.0 * j / k, torque_comp=0.7)


def check_plan(cfg: Config, p: Plan) -> None:
    """A plan handed to the daemon (run --excitation) against this config's limits: an IdentifyError naming what
    is out of them (the supervisor would stop it anyway; this refuses it before anything moves)."""
    lim, over = cfg.controller.limits, cfg.supervisor.overspeed_rpm * RPM_RAD_S
    if not (lim.u_min < 0 < lim.u_max and p.amplitude_u <= 0.5 * min(lim.u_max, -lim.u_min)):
        raise IdentifyError(f"excitation plan amplitude_u = {p.amplitude_u:g}: expected at most half the command "
                            f"range (controller.limits u_min {lim.u_min:g} / u_max {lim.u_max:g})", field="amplitude_u")
    if not p.w_hi < over:
        raise IdentifyError(f"excitation plan w_hi = {p.w_hi / RPM_RAD_S:.0f} rpm: expected below "
                            f"supervisor.overspeed_rpm ({over / RPM_RAD_S:g})", field="w_hi")
    for i, seg in enumerate(p.segments):
        if any(not w <= p.w_hi for w in seg.set_speeds_rad_s):
            raise IdentifyError(f"excitation plan segments[{i}].set_speeds_rad_s: expected every set speed at or "
                                f"below w_hi ({p.w_hi / RPM_RAD_S:.0f} rpm)", field="set_speeds_rad_s")


class Excitation:
    """Duck-typed Controller for the tick (reset/step/flags/last): the excitation's U. Deterministic."""

    def __init__(self, cfg: Config, p: Plan, seg: SegmentPlan):
        dt = cfg.loop.dt_s
        n = int(round(seg.duration_s / dt)) + 1000
        rng = np.random.default_rng(seg.seed)
        self.prbs = p.amplitude_u * prbs(n, dt, p.hold_min_s, p.hold_max_s, rng)
        self.n_per_set = max(1, int(round(seg.duration_s / dt / len(seg.set_speeds_rad_s))))
        self.sets = seg.set_speeds_rad_s
        rig = cfg.rig
        self.k_rig, self.b_rig = rig.k_nm_per_u, rig.damping_nms_per_rad
        self.kp, self.comp, self.amp = p.kp_u_per_rad_s, p.torque_comp, p.amplitude_u
        self.w_lo, self.w_hi = p.w_lo, p.w_hi
        lim = cfg.controller.limits
        self.u_min, self.u_max = 0.9 * lim.u_min, 0.9 * lim.u_max
        s = cfg.controller.sensors
        self.t_sign, self.t_offset = float(s.torque_sign), s.torque_offset_nm  # the Tick sets t_offset to a tare
        self.k = 0
        self.flags = 0
        self.last = Step(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0)

    def reset(self, w: float, t_meas: float, dp: float, u_now: float | None = None, resume: bool = False) -> None:
        if not resume:
            self.k = 0
        self.flags = 0
        self.last = Step(0.0, w, self.t_sign * t_meas - self.t_offset, 0.0, 0.0, 0.0, 0)

    def step(self, w: float, t_meas: float, dp: float, fresh: bool = True) -> Step:  # (fresh: unused)
        k = self.k
        self.k = k + 1
        w_set = self.sets[min(k // self.n_per_set, len(self.sets) - 1)]
        tm = self.t_sign * t_meas - self.t_offset
        u_ff = (self.b_rig * w_set - self.comp * tm) / self.k_rig
        u_fb = self.kp * (w_set - w)
        u = u_ff + u_fb + self.prbs[min(k, len(self.prbs) - 1)]
        if w > self.w_hi:  # speed guard: never toward the overspeed
            u = min(u, u_ff - self.amp)
        elif w < self.w_lo:
            u = max(u, u_ff + self.amp)
        u = self.u_max if u > self.u_max else self.u_min if u < self.u_min else u
        if not math.isfinite(u):
            u = 0.0
        self.last = Step(u, w_set, tm, 0.0, u_ff, u_fb, 0)
        return self.last


def vehicle_torque(level: float, duration_s: float, seed: int) -> Profile:
    """T_veh(t) of a vehicle segment: steps between +-level, +-level/2, each held a random 0.3-1.5 s (the vehicle
    in gear, any torque). As data (runner.Profile "table"), so the emulator process over the bus applies the same."""
    rng = np.random.default_rng(seed + 1000)
    t, ts, vs = 0.0, [], []
    while t < duration_s + 2.0:
        ts.append(t)
        vs.append(float(level * rng.choice((-1.0, -0.5, 0.5, 1.0))))
        t += rng.uniform(0.3, 1.5)
    return Profile("table", times=tuple(ts), values=tuple(vs))


def segment_profile(seg: SegmentPlan) -> Profile:
    """The vehicle side during a segment: passive (T_veh = 0) or the torque steps."""
    if seg.kind == "vehicle":
        return vehicle_torque(seg.vehicle_torque_nm, seg.duration_s, seg.seed)
    return Profile("const", 0.0)


LEAD_S = 0.1  # offline: WAIT_SENSORS -> READY -> RUNNING takes a dozen ticks before the segment starts


# --------------------------------------------------------------------------------------------------
# Running the excitation (offline, or through the daemon and the emulator on a bus: procedures/bus_runner.py)
# --------------------------------------------------------------------------------------------------
def offline_segment(cfg: Config, pc: PlantConfig, p: Plan, i: int) -> dict[str, np.ndarray]:
    """Segment i through sim.run with the Excitation as the tick's controller (the supervisor's limits and faults
    apply); the samples from the first RUNNING tick on."""
    from vvdyno_rt.offline import sim
    from vvdyno_rt.procedures.runner import const_cycle

    seg = p.segments[i]
    exc = Excitation(cfg, p, seg)
    ratio = cfg.vehicle.ratio_m_per_rad
    res = sim.run(cfg, pc, duration_s=seg.duration_s + LEAD_S,
                  cycle=const_cycle(seg.set_speeds_rad_s[0] * ratio, seg.duration_s + LEAD_S),
                  t_veh_profile=segment_profile(seg), mode="identify", hold=True, controller=exc)
    if res.fault != "NONE":
        t, _, _, e = next(ev for ev in res.events if ev[2] == "fault")
        raise IdentifyError(f"segment {seg.kind}: the supervisor faulted ({res.fault}, {e}) at t = {t:.3f} s; "
                            "the excitation was stopped (safe command)")
    i0 = sim.running_from(res.samples)
    return {k: v[i0:] for k, v in res.samples.items()}


def measured(cfg: Config, seg: SegmentPlan, s: dict[str, np.ndarray]) -> dict:
    """What the fit takes from a segment's samples (from its first RUNNING tick): the measured U, w, T_meas (sign
    and offset applied) and dP over the segment's duration."""
    n = int(round(seg.duration_s / cfg.loop.dt_s))
    if len(s["u"]) < n:
        raise IdentifyError(f"segment {seg.kind}: {len(s['u'])} RUNNING samples, expected {n} "
                            f"({seg.duration_s:g} s at {cfg.loop.rate_hz:g} Hz)")
    sn = cfg.controller.sensors
    # a tick that ran on a held torque-cell sample (its frame came late: over a bus, the cell's clock and the
    # loop's drift in phase) measured the shaft one sample staler than the rest: the fit leaves those out
    held = (s["flags"][:n].astype(np.int64) & FLAG_NO_NEW_CELL) != 0
    w, tm = s["w_rad_s"][:n], sn.torque_sign * s["t_meas_nm"][:n] - sn.torque_offset_nm
    if held.any() and not held.all():  # where the model takes them as inputs: between the samples around them
        ok = np.nonzero(~held)[0]
        hi = np.nonzero(held)[0]
        w, tm = w.copy(), tm.copy()
        w[hi] = np.interp(hi, ok, w[ok])
        tm[hi] = np.interp(hi, ok, tm[ok])
    return {"kind": seg.kind, "u": s["u"][:n], "w": w, "tm": tm,
            "dp": s["dp_pa"][:n], "w_max": float(np.max(w)), "held": held}


def daemon_segment(s: dict[str, np.ndarray], seg: SegmentPlan, dt: float, command_timeout_ms: float,
                   where: str) -> tuple[dict[str, np.ndarray], dict]:
    """A daemon's recording of an excitation segment (`run --excitation`), from its first RUNNING tick on, one
    sample per tick, and what was done to it: a tick the daemon skipped (a late wake-up) repeats the one before it,
    flagged as a held cell sample (measured() leaves those out of the fit), with the command the drive then applied
    (the last one for the drive's command timeout, then U = 0). Measured signals only."""
    run = np.nonzero(s["state"] == int(State.RUNNING))[0]
    if not len(run):
        raise IdentifyError(f"{where}: the daemon never ran the excitation (no RUNNING tick)")
    i0 = int(run[0])
    k = s["tick"][i0:].astype(np.int64)
    n = int(k[-1] - k[0]) + 1
    idx = np.searchsorted(k, k[0] + np.arange(n), side="right") - 1  # each tick: the last sample at or before it
    out = {c: v[i0:][idx] for c, v in s.items()}
    filled = np.concatenate(([False], idx[1:] == idx[:-1]))
    out["flags"] = np.where(filled, out["flags"].astype(np.int64) | FLAG_NO_NEW_CELL, out["flags"])
    since = np.arange(n) - np.maximum.accumulate(np.where(filled, 0, np.arange(n)))  # ticks since one was sent
    out["u"] = np.where(since > command_timeout_ms * 1e-3 / dt, 0.0, out["u"])
    m = min(n, int(round(seg.duration_s / dt)))  # the segment's ticks (what the fit takes)
    got = int(np.searchsorted(k, k[0] + m))
    held = int(np.count_nonzero(out["flags"][:m].astype(np.int64) & FLAG_NO_NEW_CELL))
    stats = {"ticks": m, "ticks_skipped_filled": m - got, "ticks_held": held,
             "ticks_not_running": int(np.count_nonzero(out["state"][:m] != int(State.RUNNING)))}
    return out, stats


def from_runs(paths: list[str], *, command_timeout_ms: float = 10.0,
              delay_samples: float | None = None) -> tuple[dict, Config]:
    """identify --from-runs: fit run databases the daemon recorded with `run --excitation PLAN --segment i` (on a
    rig, or wherever): each one's segment (meta excitation_json) and configuration (meta config_yaml, read as
    strictly as a config file) and its measured samples only -- U, the encoder speed, the cell torque, ΔP; no truth.
    The runs must share one loop rate and one cell sign convention (the fit takes the first one's configuration)."""
    from vvdyno_rt.config import load_stored
    from vvdyno_rt.errors import ConfigError
    from vvdyno_rt.telemetry.rundb import read_meta, read_samples

    if not paths:
        raise IdentifyError("--from-runs: no run database given")
    cfg0, segs, runs = None, [], []
    for path in paths:
        try:
            meta = read_meta(path)
        except Exception as e:  # noqa: BLE001 - not a database, or not ours
            raise IdentifyError(f"--from-runs {path}: not a vvdyno-rt run database ({e})") from None
        ex = meta.get("excitation_json")
        if not ex:
            raise IdentifyError(f"--from-runs {path}: not an excitation run (meta has no excitation_json: record it "
                                "with `vvdyno-rt run --excitation PLAN --segment N`)")
        try:
            cfg = load_stored(Config, meta.get("config_yaml") or "", f"{path} meta config_yaml")
        except ConfigError as e:
            raise IdentifyError(f"--from-runs {path}: {e}") from None
        try:
            d = json.loads(ex)
            seg = SegmentPlan(kind=str(d["kind"]), duration_s=float(d["duration_s"]),
                              set_speeds_rad_s=[float(x) for x in d["set_speeds_rad_s"]], seed=int(d["seed"]),
                              vehicle_torque_nm=float(d.get("vehicle_torque_nm", 0.0)))
            if not 0 < seg.duration_s <= MAX_SEGMENT_S:
                raise ValueError(f"duration_s {seg.duration_s:g}")
        except (ValueError, KeyError, TypeError) as e:
            raise IdentifyError(f"--from-runs {path}: meta excitation_json is damaged ({e})") from None
        if cfg0 is None:
            cfg0 = cfg
        elif cfg.loop.dt_s != cfg0.loop.dt_s or cfg.controller.sensors != cfg0.controller.sensors:
            raise IdentifyError(f"--from-runs {path}: recorded at another loop rate or cell sign / offset than "
                                f"{paths[0]}: one fit takes one rig's recordings")
        s, stats = daemon_segment(read_samples(path), seg, cfg.loop.dt_s, command_timeout_ms, f"--from-runs {path}")
        segs.append(measured(cfg, seg, s))
        runs.append({"db": str(path), "segment": d.get("segment"), "kind": seg.kind, **stats})
    assert cfg0 is not None
    fr = fit(segs, cfg0, delay_samples=delay_samples, over_bus=True)
    return {"runs": runs, "params": fr.params, "ci95": fr.ci95, "fixed": fr.fixed, "residuals": fr.residuals,
            "delay_samples": fr.delay_samples, "cost": fr.cost, "nfev": fr.nfev, "notes": fr.notes,
            "controller_model": controller_model(fr.params), "fragment": fragment(fr.params, cfg0),
            "max_speed_rpm": max(x["w_max"] for x in segs) / RPM_RAD_S}, cfg0


def run_excitation(cfg: Config, pc: PlantConfig, p: Plan, runner=None) -> list[dict]:
    """Each segment of the plan, offline (runner None) or through runner.identify_segment(cfg, pc, p, i) (the
    daemon and the emulator as processes on a bus: procedures/bus_runner.py); the RUNNING ticks' measured signals."""
    out = []
    for i, seg in enumerate(p.segments):
        s = offline_segment(cfg, pc, p, i) if runner is None else runner.identify_segment(cfg, pc, p, i)
        out.append(measured(cfg, seg, s))
    return out


# --------------------------------------------------------------------------------------------------
# The fit
# --------------------------------------------------------------------------------------------------
@dataclass
class FitResult:
    params: dict[str, float]
    ci95: dict[str, float]  # half-width of the 95 % interval
    fixed: list[str]
    residuals: dict[str, dict]
    delay_samples: float  # command to measurement, in samples (quarter samples when fitted)
    cost: float
    nfev: int
    notes: list[str] = field(default_factory=list)


def _filter(c: np.ndarray | float, g: float, x: np.ndarray, y0: float) -> np.ndarray:
    """y[0] = y0, y[j+1] = c y[j] + g x[j] (len(x) outputs: y[0..n-1])."""
    from scipy.signal import lfilter

    y = lfilter([g], [1.0, -c], x[:-1], zi=[c * y0])[0]
    return np.concatenate(([y0], y))


def _split(delay: float) -> tuple[int, float]:
    """A delay in samples -> (whole samples, fraction)."""
    d = int(math.floor(delay))
    return d, float(delay) - d


def _segment_residuals(th: dict, seg: dict, dt: float, dp_nom: float, delay: float, window: int,
                       sw: float, st: float, drop_held: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
    from scipy.signal import lfilter

    u, wm, tm, dp = seg["u"], seg["w"], seg["tm"], seg["dp"]
    delay, frac = _split(delay)
    if frac:  # a fractional delay (a bus's latency is not a whole tick): U interpolated between its ticks
        u = np.concatenate((u[:1], (1.0 - frac) * u[1:] + frac * u[:-1]))
    n = len(u) - delay
    phi = 1.0 - math.exp(-th["a_rad_s"] * dt)
    d = np.concatenate(([0.0], lfilter([phi], [1.0, -(1.0 - phi)], u[:n - 1])))
    w_true_meas = wm[delay:delay + n]  # the cell's speed of state j
    tm_state = tm[delay:delay + n]
    kq = np.where(d * w_true_meas < 0.0, th["k_pump_nm_per_u"], th["k_motor_nm_per_u"])
    thyd = kq * (dp[:n] / dp_nom) * d
    b = th["damping_nms_per_rad"]
    if seg["kind"] == "passive":
        j = th["j_dyno_kgm2"] + th["j_trans_kgm2"]
        x = thyd
    else:
        j = th["j_dyno_kgm2"]
        # the torque across the cell during step j: the emulator's shaft takes the vehicle torque of the step's end
        # with the dyno torque of its start (forward Euler), so the cell's reading of state j + 1 (the vehicle's
        # torque then; the dyno's share J_trans/J_shaft of it moves little in a step). With state j's reading
        # instead, every vehicle-torque step would leave J_dyno^-1 dt (J_dyno/J_shaft) dT_veh in the window's speed.
        x = thyd + np.concatenate((tm[delay + 1:delay + n], tm[-1:]))
    c, g = 1.0 - dt * b / j, dt / j
    wmod = np.empty(n)
    for s0 in range(0, n, window):
        s1 = min(n, s0 + window)
        wmod[s0:s1] = _filter(c, g, x[s0:s1], w_true_meas[s0])
    rw = (wmod - w_true_meas) / sw
    rt = None
    if seg["kind"] == "passive":
        tmod = -(th["j_trans_kgm2"] / j) * (thyd - b * wmod)
        rt = (tmod - tm_state) / st
    held = seg.get("held")
    if drop_held and held is not None and held.any():
        keep = ~held[delay:delay + n]
        rw = rw[keep]
        rt = rt[keep] if rt is not None else None
    return rw, rt


def fit(segments: list[dict], cfg: Config, *, delay_samples: float | None = None, window_s: float = 2.0,
        j_dyno_fixed: float | None = None, over_bus: bool = False) -> FitResult:
    """The physical model's parameters from the excitation's measured signals (module doc). delay_samples: the
    loop's transport delay in samples, command to measurement (None: the best of 0..3 by cost, then, over_bus, refined
    in quarter samples around it). j_dyno_fixed: the scale when no segment has a vehicle torque (K and J not separable
    otherwise). over_bus: the data came through a bus and two processes (identify with a runner): the latency is not
    a whole tick, and a stall of either process leaves a burst of residuals the model cannot explain, so the loss is
    robust (soft L1 beyond BUS_LOSS_SCALE of each group's rms) instead of squares; offline neither happens."""
    from scipy.optimize import least_squares

    if not segments:
        raise IdentifyError("no excitation segments to fit")
    dt = cfg.loop.dt_s
    rig = cfg.rig
    dp_nom = rig.dp_nominal_pa
    s = cfg.controller.sensors
    sw = max(s.speed_resolution_rpm * RPM_RAD_S / math.sqrt(12.0), s.speed_noise_std_rpm * RPM_RAD_S, 1e-4)
    st = max(math.hypot(s.torque_noise_std_nm, s.torque_resolution_nm / math.sqrt(12.0)), 1e-3)
    window = max(10, int(round(window_s / dt)))
    has_vehicle = any(sg["kind"] == "vehicle" for sg in segments)
    notes = []
    fixed: dict[str, float] = {}
    if not has_vehicle:
        fixed["j_dyno_kgm2"] = j_dyno_fixed if j_dyno_fixed is not None else rig.j_dyno_kgm2
        notes.append(f"no vehicle-torque segment: K and J are not separable with T_veh = 0 (T_meas = -J_trans dw/dt); "
                     f"J_dyno fixed at {fixed['j_dyno_kgm2']:g} kg m^2 (assumed, not identified), K and b scale with it")
    p0 = {"k_pump_nm_per_u": rig.k_nm_per_u, "k_motor_nm_per_u": rig.k_nm_per_u, "a_rad_s": rig.a_rad_s,
          "damping_nms_per_rad": max(rig.damping_nms_per_rad, 1e-3), "j_dyno_kgm2": rig.j_dyno_kgm2,
          "j_trans_kgm2": rig.j_trans_kgm2}
    free = [k for k in PARAMS if k not in fixed]
    scale = np.array([p0[k] for k in free])

    def unpack(x: np.ndarray) -> dict:
        th = dict(fixed)
        th.update({k: float(v) for k, v in zip(free, x * scale)})
        return th

    def stacked(delay: float, x: np.ndarray, weights: dict | None = None) -> np.ndarray:
        """Every segment's residual groups in one vector, each over its weight."""
        th = unpack(x)
        parts = []
        for i, sg in enumerate(segments):
            rw, rt = _segment_residuals(th, sg, dt, dp_nom, delay, window, sw, st)
            parts.append(rw / (weights or {}).get((i, "w"), 1.0))
            if rt is not None:
                parts.append(rt / (weights or {}).get((i, "t"), 1.0))
        return np.concatenate(parts)

    def solve(delay: float, weights: dict[tuple[int, str], float], x0: np.ndarray | None = None):
        def res(x):
            return stacked(delay, x, weights)

        lb = np.array([0.0 if k == "damping_nms_per_rad" else 1e-3 for k in free])
        robust = {"loss": "soft_l1", "f_scale": BUS_LOSS_SCALE} if over_bus else {}
        r = least_squares(res, np.ones(len(free)) if x0 is None else x0, bounds=(lb, np.full(len(free), np.inf)), x_scale="jac",
                          method="trf", xtol=1e-10, ftol=1e-10, gtol=1e-10, max_nfev=200, **robust)
        return r, res

    def group_rms(th: dict, delay: int) -> dict:
        out = {}
        for i, sg in enumerate(segments):
            rw, rt = _segment_residuals(th, sg, dt, dp_nom, delay, window, sw, st)
            out[(i, "w")] = float(np.sqrt(np.mean(rw**2))) or 1.0
            if rt is not None:
                out[(i, "t")] = float(np.sqrt(np.mean(rt**2))) or 1.0
        return out

    delays = [delay_samples] if delay_samples is not None else [0, 1, 2, 3]
    best = None
    tried = []  # (delay, first-pass solution) for the delay's own uncertainty below
    for dl in delays:
        r, _ = solve(dl, {})
        tried.append((dl, r))
        if best is None or r.cost < best[1].cost:
            best = (dl, r)
    if delay_samples is None and over_bus:
        # quarter samples around the best whole one, each fitted from its solution: over a bus the latency is not a
        # whole tick (and the loop's and the cell's clocks drift in phase); the emulator in one process has whole
        # ticks by construction
        d0, x0 = best[0], best[1].x
        for dl in (d0 - 0.75, d0 - 0.5, d0 - 0.25, d0 + 0.25, d0 + 0.5, d0 + 0.75):
            if dl >= 0:
                r, _ = solve(dl, {}, x0)
                tried.append((dl, r))
                if r.cost < best[1].cost:
                    best = (dl, r)
    delay = best[0]
    # the delay is a parameter too, and a weak one: through the swashplate's lag a sample of delay looks much like a
    # slightly slower swashplate. Every delay the data do not reject (its cost within the 95 % chi-square(1) step,
    # 3.84 / 2 in units of the residuals' variance times their correlation time) adds its parameters' distance from
    # the best one to the intervals (a profile over the delay). Offline the delay is sharp; over a bus (latency,
    # jitter) it is not, and the intervals say so.
    _, r0 = best
    tau0 = _autocorr_time(r0.fun)
    var0 = float(np.mean(r0.fun**2))
    plausible = [(dl, r) for dl, r in tried if dl != delay and (r.cost - r0.cost) <= 0.5 * 3.84 * var0 * tau0]
    spread = np.zeros(len(free))
    for _, r in plausible:
        spread = np.maximum(spread, np.abs(r.x - r0.x) * scale)
    if plausible:
        notes.append(f"the delay is not sharp: {', '.join(f'{dl:g}' for dl, _ in sorted(plausible, key=lambda t: t[0]))} "
                     f"samples fit about as well as {delay:g}; the intervals include the parameters' spread over them")
    # second pass: each residual group weighted by its own rms (a segment's output-error residual is not the
    # sensor's noise alone: the integrated cell noise of a vehicle segment, quantization, model error)
    wts = group_rms(unpack(best[1].x), delay)
    r, resf = solve(delay, wts)
    th = unpack(r.x)
    rr = resf(r.x)
    # covariance from the Jacobian, inflated by the residuals' integrated autocorrelation time (they are not white)
    tau = _autocorr_time(rr)
    jac = r.jac / scale  # d res / d (natural parameter): x is the parameter over its scale
    try:
        cov = np.linalg.inv(jac.T @ jac) * float(np.mean(rr**2)) * tau
        half = 1.96 * np.sqrt(np.clip(np.diag(cov), 0.0, None))
    except np.linalg.LinAlgError:
        half = np.full(len(free), math.inf)
        notes.append("the Jacobian is singular: a parameter is not identifiable from this excitation")
    ci = {k: float(h + sp) for k, h, sp in zip(free, half, spread)}
    for k in fixed:
        ci[k] = math.nan
    residuals = {}
    for i, sg in enumerate(segments):
        rw, rt = _segment_residuals(th, sg, dt, dp_nom, delay, window, sw, st)
        residuals[f"{i}:{sg['kind']}"] = {
            "speed_rms_rpm": float(np.sqrt(np.mean((rw * sw) ** 2)) / RPM_RAD_S),
            "speed_max_rpm": float(np.max(np.abs(rw * sw)) / RPM_RAD_S),
            **({"torque_rms_nm": float(np.sqrt(np.mean((rt * st) ** 2)))} if rt is not None else {}),
        }
    if not r.success:
        notes.append(f"least_squares did not converge: {r.message}")
    return FitResult(params=th, ci95=ci, fixed=list(fixed), residuals=residuals, delay_samples=delay,
                     cost=float(r.cost), nfev=int(r.nfev), notes=notes)


def fit_traces(segments: list[dict], params: dict, delay: float, cfg: Config, window_s: float = 2.0) -> list[dict]:
    """Per segment: the measured speed and the fitted model's, as the fit compares them (output error over
    window_s pieces) -- for the fit's figure (commission)."""
    dt = cfg.loop.dt_s
    window = max(1, int(round(window_s / dt)))
    out = []
    for sg in segments:
        rw, _ = _segment_residuals(params, sg, dt, cfg.rig.dp_nominal_pa, delay, window, 1.0, 1.0, drop_held=False)
        di = _split(delay)[0]
        wm = sg["w"][di:di + len(rw)]
        out.append({"kind": sg["kind"], "t": np.arange(len(rw)) * dt, "w_meas": wm, "w_model": wm + rw})
    return out


def _autocorr_time(r: np.ndarray, max_lag: int = 2000) -> float:
    """1 + 2 sum of the residuals' autocorrelation up to its first sign change (>= 1): the factor by which
    correlated residuals have fewer independent samples than they have samples."""
    x = r - r.mean()
    v = float(np.dot(x, x))
    if v <= 0:
        return 1.0
    n = len(x)
    m = min(max_lag, n // 4)
    f = np.fft.rfft(x, 2 * n)
    ac = np.fft.irfft(f * np.conj(f))[:m] / v
    neg = np.nonzero(ac <= 0)[0]
    end = int(neg[0]) if len(neg) else m
    return max(1.0, 1.0 + 2.0 * float(np.sum(ac[1:end])))


# --------------------------------------------------------------------------------------------------
# From the physical model to the controller's
# --------------------------------------------------------------------------------------------------
def controller_model(p: dict) -> dict:
    """eq. 10 -> eq.-12 form: k = a K / J_shaft, p1 = a, p2 = b / J_shaft, K the mean of the quadrants."""
    k_mean = 0.5 * (p["k_pump_nm_per_u"] + p["k_motor_nm_per_u"])
    j = p["j_dyno_kgm2"] + p["j_trans_kgm2"]
    return {"k": p["a_rad_s"] * k_mean / j, "p1": p["a_rad_s"], "p2": p["damping_nms_per_rad"] / j,
            "k_nm_per_u": k_mean, "j_shaft_kgm2": j}


def plant_truth(pc: PlantConfig, cfg: Config) -> dict:
    """The emulator's parameters in the fit's terms (K at the controller's nominal dP): for tests and benches."""
    a = pc.actuator
    kd = a.displacement_max_cc_per_rev * 1e-6 / (2 * math.pi) * cfg.rig.dp_nominal_pa
    return {"k_pump_nm_per_u": a.efficiency_pumping * kd, "k_motor_nm_per_u": a.efficiency_motoring * kd,
            "a_rad_s": 1.0 / a.swash_time_constant_s, "damping_nms_per_rad": pc.shaft.damping_nms_per_rad,
            "j_dyno_kgm2": pc.shaft.j_dyno_kgm2, "j_trans_kgm2": pc.shaft.j_trans_kgm2}


def fragment(p: dict, cfg: Config) -> dict:
    """The config fragment that layers on the rig config: rig.* physical (efficiency from the mean K at the rig's
    nominal dP and displacement; if that efficiency would be outside (0.05, 1], the displacement instead) and
    controller.feedback.model from them."""
    m = controller_model(p)
    rig = cfg.rig
    per_eff = rig.dp_nominal_pa * rig.displacement_max_cc_per_rev * 1e-6 / (2 * math.pi)
    eta = m["k_nm_per_u"] / per_eff
    r = {"j_dyno_kgm2": _r(p["j_dyno_kgm2"]), "j_trans_kgm2": _r(p["j_trans_kgm2"]),
         "damping_nms_per_rad": _r(p["damping_nms_per_rad"]), "swash_time_constant_s": _r(1.0 / p["a_rad_s"])}
    if 0.05 <= eta <= 1.0:
        r["efficiency"] = _r(eta)
    else:
        r["displacement_max_cc_per_rev"] = _r(m["k_nm_per_u"] / (rig.efficiency * rig.dp_nominal_pa * 1e-6 / (2 * math.pi)))
    return {"rig": r, "controller": {"feedback": {"model": {"k": _r(m["k"]), "p1": _r(m["p1"]), "p2": _r(m["p2"])}}}}


def _r(x: float) -> float:
    return float(f"{x:.6g}")


def identify(cfg: Config, pc: PlantConfig, p: Plan | None = None, runner=None, **fit_kw) -> dict:
    """Plan (default), run (offline, or through `runner` on a bus), fit; a JSON-able result."""
    p = p or plan(cfg)
    segs = run_excitation(cfg, pc, p, runner)
    fit_kw.setdefault("over_bus", runner is not None)
    fr = fit(segs, cfg, **fit_kw)
    return {"plan": p.as_dict(), "params": fr.params, "ci95": fr.ci95, "fixed": fr.fixed,
            "residuals": fr.residuals, "delay_samples": fr.delay_samples, "cost": fr.cost, "nfev": fr.nfev,
            "notes": fr.notes, "controller_model": controller_model(fr.params), "fragment": fragment(fr.params, cfg),
            "max_speed_rpm": max(s["w_max"] for s in segs) / RPM_RAD_S}


__all__ = ["IdentifyError", "Excitation", "Plan", "plan", "check_plan", "segment_profile", "offline_segment", "measured", "daemon_segment", "from_runs", "run_excitation", "fit", "fit_traces", "controller_model", "fragment",
           "identify", "plant_truth", "model_vs_rig", "model_vs_rig_warning"]


# --------------------------------------------------------------------------------------------------
# check: the controller's model against the rig's physics
# --------------------------------------------------------------------------------------------------
def model_vs_rig(cfg: Config) -> dict:
    """Compare controller.feedback.model (k, p1, p2) with the eq.-10 model of the rig's physical parameters
    (K = efficiency dP D_max / 2 pi, a = 1 / swash_time_constant_s, b / J_shaft). The rule: the largest relative
    error of the frequency response, max over w of |P_model(jw) / P_rig(jw) - 1| (DC: the K/b gain; high frequency:
    the loop gain k = a K / J the feedback's crossover sees), against controller.feedback.model_check_fraction.
    Each parameter's own relative difference is reported beside it (K = k J / p1, a = p1, b / J = p2, k)."""
    m = cfg.controller.feedback.model
    rig = cfg.rig
    j = rig.j_shaft_kgm2
    a_m, p2_m = (m.p1, m.p2) if m.p1 >= m.p2 else (m.p2, m.p1)
    k_rig, a_rig, bj_rig = rig.k_nm_per_u, rig.a_rad_s, rig.damping_nms_per_rad / j
    kk_rig = a_rig * k_rig / j
    lo = 1e-3 * max(min(p2_m, bj_rig), 1e-6)
    hi = 1e3 * max(a_m, a_rig)
    w = np.concatenate(([0.0], np.logspace(math.log10(lo), math.log10(hi), 600)))
    s = 1j * w
    ratio = (m.k / kk_rig) * (s + a_rig) * (s + bj_rig) / ((s + a_m) * (s + p2_m))
    err = np.abs(ratio - 1.0)
    err_inf = abs(m.k / kk_rig - 1.0)
    i = int(np.argmax(err))
    worst, w_worst = (float(err[i]), float(w[i])) if err[i] >= err_inf else (err_inf, math.inf)
    tol = cfg.controller.feedback.model_check_fraction

    def rel(model: float, rigv: float) -> float:
        return model / rigv - 1.0 if rigv > 0 else math.inf

    params = {
        "K_nm_per_u": {"model": m.k * j / a_m, "rig": k_rig},
        "a_rad_s": {"model": a_m, "rig": a_rig},
        "b_over_j_per_s": {"model": p2_m, "rig": bj_rig},
        "k_loop_gain": {"model": m.k, "rig": kk_rig},
    }
    for v in params.values():
        v["rel_diff"] = rel(v["model"], v["rig"])
    return {"tolerance_fraction": tol, "freq_response_max_rel_error": worst,
            "at_rad_s": w_worst if math.isfinite(w_worst) else "inf", "params": params,
            "rig_model": {"k": kk_rig, "p1": a_rig, "p2": bj_rig}, "warn": bool(worst > tol)}


def model_vs_rig_warning(c: dict) -> str | None:
    if not c["warn"]:
        return None
    worst = sorted(c["params"].items(), key=lambda kv: -abs(kv[1]["rel_diff"]))
    diffs = ", ".join(f"{k} {v['model']:.4g} vs {v['rig']:.4g} ({100 * v['rel_diff']:+.1f} %)" for k, v in worst[:3])
    at = c["at_rad_s"]
    where = "at high frequency" if at == "inf" else f"at {at:.3g} rad/s"
    return (f"controller.feedback.model disagrees with the rig's physics (rig.*) by "
            f"{100 * c['freq_response_max_rel_error']:.1f} % of the frequency response {where} (limit "
            f"{100 * c['tolerance_fraction']:.0f} %, controller.feedback.model_check_fraction): {diffs}; "
            "identify the rig (vvdyno-rt identify --out) or fix rig.* / the model")
