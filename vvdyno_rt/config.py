"""Configuration: pydantic models, layered YAML files, --set overrides, errors that name file and field.

Two documents:
  * the controller config (what runs on the test cell): rig, vehicle, controller, loop, supervisor, can
  * the plant config (the emulator's truth, its own file): config/plant/*.yaml

Both load the same way: embedded defaults <- file 1 <- file 2 ... <- --set a.b.c=value (later wins).
A bad file or value raises ConfigError, whose message names the file (or --set), the dotted field
path and what was expected; the CLI turns it into exit status 2 before anything runs.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Annotated, Any, Literal, Union

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from .bus.config import CanConfig
from .units import LBF_N, MPH_MPS, PSI_PA

PosFloat = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNegFloat = Annotated[float, Field(ge=0, allow_inf_nan=False)]
Finite = Annotated[float, Field(allow_inf_nan=False)]


class ConfigError(Exception):
    """Invalid configuration. str() is the full, human-readable message."""


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True, frozen=False)


# --------------------------------------------------------------------------------------------------
# Rig (the dyno as the controller believes it to be)
# --------------------------------------------------------------------------------------------------
class RigConfig(_Model):
    j_dyno_kgm2: PosFloat = 0.2436
    j_trans_kgm2: PosFloat = 0.0064
    damping_nms_per_rad: NonNegFloat = 0.0667
    efficiency: Annotated[float, Field(gt=0, le=1)] = 0.8
    swash_time_constant_s: PosFloat = 0.18
    dp_nominal_psi: PosFloat = 2100.0
    # D_max chosen so that K = eta * dP * D_max / (2 pi) = 116.78 N*m per unit U (eq. 10: a K / J = 2595)
    displacement_max_cc_per_rev: PosFloat = 63.34

    @property
    def j_shaft_kgm2(self) -> float:
        return self.j_dyno_kgm2 + self.j_trans_kgm2

    @property
    def dp_nominal_pa(self) -> float:
        return self.dp_nominal_psi * PSI_PA

    @property
    def k_nm_per_u(self) -> float:
        """Torque per unit displacement command at nominal pressure (eq. 9)."""
        return self.efficiency * self.dp_nominal_pa * self.displacement_max_cc_per_rev * 1e-6 / (2 * math.pi)

    @property
    def a_rad_s(self) -> float:
        return 1.0 / self.swash_time_constant_s


# --------------------------------------------------------------------------------------------------
# Vehicle and road load
# --------------------------------------------------------------------------------------------------
class PhysicalRoadLoad(_Model):
    kind: Literal["physical"] = "physical"
    crr: NonNegFloat = 0.010
    cd_a_m2: NonNegFloat = 0.70
    air_density_kg_m3: PosFloat = 1.2


class CoastdownRoadLoad(_Model):
    """Coastdown target coefficients F = A + B v + C v^2, in SI or in the customary units (not both)."""

    kind: Literal["coastdown"] = "coastdown"
    a_n: NonNegFloat | None = None
    b_n_per_mps: Finite | None = None
    c_n_per_mps2: NonNegFloat | None = None
    a_lbf: NonNegFloat | None = None
    b_lbf_per_mph: Finite | None = None
    c_lbf_per_mph2: NonNegFloat | None = None

    @model_validator(mode="after")
    def _one_unit_system(self) -> CoastdownRoadLoad:
        si = [self.a_n, self.b_n_per_mps, self.c_n_per_mps2]
        us = [self.a_lbf, self.b_lbf_per_mph, self.c_lbf_per_mph2]
        have_si = any(v is not None for v in si)
        have_us = any(v is not None for v in us)
        if have_si and have_us:
            raise ValueError("give the coefficients either in SI (a_n, b_n_per_mps, c_n_per_mps2) or in lbf units, not both")
        if not have_si and not have_us:
            raise ValueError("coastdown road load needs a_n, b_n_per_mps, c_n_per_mps2 (or a_lbf, b_lbf_per_mph, c_lbf_per_mph2)")
        return self

    def si(self) -> tuple[float, float, float]:
        """(A [N], B [N/(m/s)], C [N/(m/s)^2])."""
        if self.a_n is not None or self.b_n_per_mps is not None or self.c_n_per_mps2 is not None:
            return (self.a_n or 0.0, self.b_n_per_mps or 0.0, self.c_n_per_mps2 or 0.0)
        return lbf_to_si(self.a_lbf or 0.0, self.b_lbf_per_mph or 0.0, self.c_lbf_per_mph2 or 0.0)


def lbf_to_si(a_lbf: float, b_lbf_per_mph: float, c_lbf_per_mph2: float) -> tuple[float, float, float]:
    return (a_lbf * LBF_N, b_lbf_per_mph * LBF_N / MPH_MPS, c_lbf_per_mph2 * LBF_N / MPH_MPS**2)


def si_to_lbf(a_n: float, b_n_per_mps: float, c_n_per_mps2: float) -> tuple[float, float, float]:
    return (a_n / LBF_N, b_n_per_mps * MPH_MPS / LBF_N, c_n_per_mps2 * MPH_MPS**2 / LBF_N)


RoadLoad = Annotated[Union[PhysicalRoadLoad, CoastdownRoadLoad], Field(discriminator="kind")]


class VehicleConfig(_Model):
    name: str = "default-car"
    mass_kg: PosFloat = 1500.0
    wheel_radius_m: PosFloat = 0.30
    final_drive_ratio: PosFloat = 4.0
    rotating_inertia_kgm2: NonNegFloat = 0.0  # wheels + axles at the wheel, added as J / R_w^2 equivalent mass
    grade_percent: Annotated[float, Field(ge=-30, le=30)] = 0.0
    standstill_speed_mps: PosFloat = 0.1  # width of the smooth sign of the rolling terms near v = 0
    road_load: RoadLoad = Field(default_factory=PhysicalRoadLoad)

    @property
    def ratio_m_per_rad(self) -> float:
        """v = w * R_w / R_diff."""
        return self.wheel_radius_m / self.final_drive_ratio

    @property
    def effective_mass_kg(self) -> float:
        return self.mass_kg + self.rotating_inertia_kgm2 / self.wheel_radius_m**2

    @property
    def j_veh_kgm2(self) -> float:
        """Equivalent vehicle inertia at the transmission output shaft (eq. 4)."""
        return self.effective_mass_kg * self.ratio_m_per_rad**2


# --------------------------------------------------------------------------------------------------
# Controller
# --------------------------------------------------------------------------------------------------
class PlantModel(_Model):
    """Second-order plant model P(s) = k / ((s + p1)(s + p2)) from U to w [rad/s]."""

    k: PosFloat = 2835.0
    p1: PosFloat = 5.6028
    p2: PosFloat = 0.2972


class ObserverConfig(_Model):
    pole_rad_s: PosFloat = 500.0
    order: Literal[2, 3] = 3  # 3 adds a torque-rate state (no lag on ramps)


class FeedforwardConfig(_Model):
    enabled: bool = True
    lambda_rad_s: PosFloat = 300.0
    damping_compensation: bool = True
    pressure_compensation: bool = True
    k_source: Literal["model", "rig"] = "model"  # K from the feedback model (k J / p1) or from the rig's physics
    prediction_s: NonNegFloat = 0.0  # T_veh extrapolated by this much (uses the 3rd observer state)
    # Adaptive torque gain per quadrant (pumping / motoring): moves the feedback's steady share into the
    # feedforward, so a wrong K or a mode-dependent efficiency stops costing tracking. 0 disables.
    adapt_rate_per_s: NonNegFloat = 0.5
    adapt_limits: tuple[PosFloat, PosFloat] = (0.7, 1.4)
    # Actuator inversion: "model" keeps a model of the swashplate driven by the clamped command, so a
    # saturated command stays at its limit until the model has arrived (the fastest torque step the rig can
    # make); "tustin" is eq. 16 as a linear filter (the paper's; its overdrive dies with lambda).
    inversion: Literal["model", "tustin"] = "model"


class FeedbackConfig(_Model):
    structure: Literal["series", "paper"] = "series"
    model: PlantModel = Field(default_factory=PlantModel)
    omega_n_rad_s: PosFloat = 150.0
    zeta: PosFloat = 1.0
    prewarp_rad_s: PosFloat | None = None  # Tustin pre-warp frequency; default omega_n
    kp_inner: PosFloat = 0.001  # structure 'paper': inner proportional loop gain [U per rad/s]
    inner_model_num: Finite = 2.835  # structure 'paper': Gp = num / (s^2 + d1 s + d0) of eq. 11
    inner_model_den: tuple[Finite, Finite] = (5.9, 4.5)
    gain_override: PosFloat | None = None  # replaces the synthesized gain (158.7 reproduces eq. 19 as printed)
    # Where the closed loop puts the model's slow (mechanical, ~0.3 rad/s) pole. null: C cancels it (the
    # paper's Youla design, T = T0 exactly), so a disturbance at the plant input decays at that pole's rate.
    slow_pole_rad_s: PosFloat | None = 5.0
    anti_windup: bool = True
    # Saturation recovery: the speed error built up while U was at its limit is handed back to the feedback
    # gently (time constant recovery_tau_s, at most recovery_torque_nm of extra dyno torque) instead of being
    # removed at the feedback's own rate with a torque overshoot. 0 / null: off.
    recovery_tau_s: NonNegFloat = 0.3
    recovery_torque_nm: PosFloat | None = 1.0
    # ... but a large speed error (a full tip-in the swashplate could not follow) is never handed back slower
    # than this time constant: the torque limit above gives way to |error| J / recovery_max_tau_s
    recovery_max_tau_s: PosFloat = 1.0

    @model_validator(mode="after")
    def _override_needs_youla(self) -> FeedbackConfig:
        if self.gain_override is not None and self.slow_pole_rad_s is not None:
            raise ValueError("gain_override scales the cancelling (Youla) design: set slow_pole_rad_s: null with it")
        return self


class LimitsConfig(_Model):
    u_min: Annotated[float, Field(ge=-1, le=1)] = -1.0
    u_max: Annotated[float, Field(ge=-1, le=1)] = 1.0
    u_rate_per_s: PosFloat | None = None
    safe_u: Annotated[float, Field(ge=-1, le=1)] = 0.0

    @model_validator(mode="after")
    def _ordered(self) -> LimitsConfig:
        if self.u_min >= self.u_max:
            raise ValueError(f"u_min ({self.u_min}) must be below u_max ({self.u_max})")
        return self


class SensorsConfig(_Model):
    torque_sign: Literal[-1, 1] = 1
    torque_offset_nm: Finite = 0.0


class ControllerConfig(_Model):
    observer: ObserverConfig = Field(default_factory=ObserverConfig)
    feedforward: FeedforwardConfig = Field(default_factory=FeedforwardConfig)
    feedback: FeedbackConfig = Field(default_factory=FeedbackConfig)
    limits: LimitsConfig = Field(default_factory=LimitsConfig)
    sensors: SensorsConfig = Field(default_factory=SensorsConfig)


class LoopConfig(_Model):
    rate_hz: Annotated[float, Field(gt=0, le=10000)] = 1000.0
    trigger: Literal["timer", "frame"] = "timer"
    spin_us: NonNegFloat = 0.0
    status_every_n: Annotated[int, Field(ge=1)] = 10
    rt_priority: Annotated[int, Field(ge=1, le=99)] = 80
    cpu_affinity: list[int] | None = None
    lock_memory: bool = True
    cpu_dma_latency: bool = True

    @property
    def dt_s(self) -> float:
        return 1.0 / self.rate_hz


class SupervisorConfig(_Model):
    stale_ms: PosFloat = 5.0
    overspeed_rpm: PosFloat = 6000.0
    torque_limit_nm: PosFloat = 1400.0
    saturation_hold_s: PosFloat = 2.0
    max_consecutive_overruns: Annotated[int, Field(ge=1)] = 20
    # one loop stall of this many periods while RUNNING (50 ms at 1 kHz; the drive's own timeout is 10 ms): fault
    max_stall_periods: Annotated[int, Field(ge=1)] = 50
    e2e_error_limit: Annotated[int, Field(ge=1)] = 10  # E2E errors within e2e_window_s -> fault
    e2e_window_s: PosFloat = 0.1
    safe_ramp_per_s: PosFloat | None = None  # None: step to safe U at once
    autostart: bool = False


class MetricsConfig(_Model):
    derivative_cutoff_hz: PosFloat = 10.0  # zero-phase low-pass for the speed derivative of eq. 5


class Config(_Model):
    """The controller's configuration (one YAML document, layered)."""

    rig: RigConfig = Field(default_factory=RigConfig)
    vehicle: VehicleConfig = Field(default_factory=VehicleConfig)
    controller: ControllerConfig = Field(default_factory=ControllerConfig)
    loop: LoopConfig = Field(default_factory=LoopConfig)
    supervisor: SupervisorConfig = Field(default_factory=SupervisorConfig)
    metrics: MetricsConfig = Field(default_factory=MetricsConfig)
    can: CanConfig = Field(default_factory=CanConfig)


# --------------------------------------------------------------------------------------------------
# Plant (emulator truth)
# --------------------------------------------------------------------------------------------------
class PlantShaft(_Model):
    j_dyno_kgm2: PosFloat = 0.2436
    j_trans_kgm2: PosFloat = 0.0064
    damping_nms_per_rad: NonNegFloat = 0.0667


class PlantActuator(_Model):
    swash_time_constant_s: PosFloat = 0.18
    displacement_max_cc_per_rev: PosFloat = 63.34
    efficiency_pumping: Annotated[float, Field(gt=0, le=1)] = 0.83  # dyno absorbing (T_dyno * w < 0)
    efficiency_motoring: Annotated[float, Field(gt=0, le=1)] = 0.77  # dyno driving
    u_min: Annotated[float, Field(ge=-1, le=1)] = -1.0
    u_max: Annotated[float, Field(ge=-1, le=1)] = 1.0
    command_timeout_ms: PosFloat = 10.0  # no DynoCommand for this long -> U = 0 (the drive's own watchdog)


class PlantPressure(_Model):
    nominal_psi: PosFloat = 2100.0
    min_psi: PosFloat = 2000.0
    max_psi: PosFloat = 2200.0
    hpu_time_constant_s: PosFloat = 2.0  # the power unit pulls dP back to nominal
    accumulator_psi_per_kj: NonNegFloat = 5.0  # dP rises with energy absorbed (charging), falls motoring

    @model_validator(mode="after")
    def _band(self) -> PlantPressure:
        if not (self.min_psi <= self.nominal_psi <= self.max_psi):
            raise ValueError("need min_psi <= nominal_psi <= max_psi")
        return self


class PlantTorqueCell(_Model):
    noise_std_nm: NonNegFloat = 0.3
    resolution_nm: NonNegFloat = 0.05
    speed_resolution_rpm: NonNegFloat = 0.1
    delay_samples: Annotated[int, Field(ge=0, le=100)] = 1
    sign: Literal[-1, 1] = 1
    offset_nm: Finite = 0.0


class PlantPowertrain(_Model):
    time_constant_s: PosFloat = 0.1
    torque_limit_nm: PosFloat = 95.0


class PlantDriver(_Model):
    """PI virtual driver on the (scaled) cycle speed, as in the paper's Fig. 7."""

    cycle: str = "udds"
    speed_scale: Annotated[float, Field(gt=0, le=2)] = 0.65
    min_speed_mps: NonNegFloat = 1.0
    kp_n_per_mps: NonNegFloat = 3000.0  # force per speed error
    ki_n_per_m: NonNegFloat = 600.0
    preview_s: NonNegFloat = 0.3  # the driver looks this far ahead on the trace


class PlantConfig(_Model):
    """The emulator's truth model (its own YAML)."""

    shaft: PlantShaft = Field(default_factory=PlantShaft)
    actuator: PlantActuator = Field(default_factory=PlantActuator)
    pressure: PlantPressure = Field(default_factory=PlantPressure)
    torque_cell: PlantTorqueCell = Field(default_factory=PlantTorqueCell)
    powertrain: PlantPowertrain = Field(default_factory=PlantPowertrain)
    driver: PlantDriver = Field(default_factory=PlantDriver)
    vehicle: VehicleConfig | None = None  # the road the emulator compares against; None: the controller's
    seed: int = 1


# --------------------------------------------------------------------------------------------------
# Loading
# --------------------------------------------------------------------------------------------------
def _deep_merge(base: dict, over: dict, origin: dict[str, str], source: str, prefix: str = "") -> dict:
    out = dict(base)
    for k, v in over.items():
        path = f"{prefix}{k}"
        same_kind = not (isinstance(v, dict) and isinstance(out.get(k), dict) and "kind" in v and v.get("kind") != out[k].get("kind", v.get("kind")))
        if isinstance(v, dict) and isinstance(out.get(k), dict) and same_kind:
            out[k] = _deep_merge(out[k], v, origin, source, path + ".")
        else:
            out[k] = v
            origin[path] = source
            if isinstance(v, dict):
                for sub in _walk(v, path + "."):
                    origin[sub] = source
    return out


def _walk(d: dict, prefix: str) -> Iterable[str]:
    for k, v in d.items():
        yield prefix + str(k)
        if isinstance(v, dict):
            yield from _walk(v, prefix + str(k) + ".")


def _read_yaml(path: Path) -> dict:
    try:
        text = path.read_text()
    except OSError as e:
        raise ConfigError(f"{path}: cannot read config file: {e.strerror or e}") from None
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f"{path}:{mark.line + 1}:{mark.column + 1}" if mark else str(path)
        problem = getattr(e, "problem", None) or str(e)
        raise ConfigError(f"{where}: invalid YAML: {problem}") from None
    if doc is None:
        return {}
    if not isinstance(doc, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level, got {type(doc).__name__}")
    return doc


def parse_set(item: str) -> tuple[list[str], Any]:
    if "=" not in item:
        raise ConfigError(f"--set {item!r}: expected dotted.path=value")
    key, raw = item.split("=", 1)
    key = key.strip()
    if not key or any(not p for p in key.split(".")):
        raise ConfigError(f"--set {item!r}: expected dotted.path=value")
    try:
        value = yaml.safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError:
        value = raw
    return key.split("."), value


def _fmt_loc(loc: Sequence[Any]) -> str:
    parts: list[str] = []
    for p in loc:
        if isinstance(p, int):
            parts.append(f"[{p}]")
        elif p in ("physical", "coastdown") and parts and parts[-1].endswith("road_load"):
            continue  # discriminated-union tag pydantic inserts in the location
        else:
            parts.append(("." if parts else "") + str(p))
    return "".join(parts)


def _source_of(path: str, origin: dict[str, str]) -> str:
    probe = path
    while probe:
        if probe in origin:
            return origin[probe]
        probe = probe.rpartition(".")[0]
    return "embedded defaults"


def _expected(err: dict, model: type[BaseModel], loc: Sequence[Any]) -> str:
    typ = err.get("type", "")
    if typ == "extra_forbidden":
        fields = _fields_at(model, loc[:-1])
        return "unknown key" + (f" (expected one of: {', '.join(fields)})" if fields else "")
    msg = err.get("msg", "invalid value")
    if "input" in err and typ not in ("missing",):
        return f"{msg}; got {err['input']!r}"
    return msg


def _fields_at(model: type[BaseModel], loc: Sequence[Any]) -> list[str]:
    cur: Any = model
    for p in loc:
        if isinstance(p, int) or cur is None:
            return []
        if p in ("physical", "coastdown"):
            cur = PhysicalRoadLoad if p == "physical" else CoastdownRoadLoad
            continue
        fields = getattr(cur, "model_fields", None)
        if not fields or p not in fields:
            return []
        ann = fields[p].annotation
        cur = _model_in(ann)
    fields = getattr(cur, "model_fields", None)
    return sorted(fields) if fields else []


def _model_in(ann: Any) -> Any:
    if isinstance(ann, type) and issubclass(ann, BaseModel):
        return ann
    for a in getattr(ann, "__args__", ()) or ():
        m = _model_in(a)
        if m is not None:
            return m
    return None


def load(
    model: type[BaseModel],
    files: Sequence[str | Path] = (),
    sets: Sequence[str] = (),
    base: dict | None = None,
) -> BaseModel:
    """Embedded defaults <- each file in order <- each --set; validate; raise ConfigError on any problem."""
    origin: dict[str, str] = {}
    # start from the embedded defaults as a document, so a partial override of a tagged union
    # (`--set vehicle.road_load.crr=0`) keeps its `kind`
    doc: dict = _deep_merge(model().model_dump(mode="json"), dict(base or {}), {}, "")
    for f in files:
        p = Path(f)
        doc = _deep_merge(doc, _read_yaml(p), origin, str(p))
    for item in sets:
        keys, value = parse_set(item)
        over: dict = {}
        cur = over
        for k in keys[:-1]:
            cur = cur.setdefault(k, {})
        cur[keys[-1]] = value
        doc = _deep_merge(doc, over, origin, f"--set {item}")
    try:
        return model.model_validate(doc)
    except ValidationError as e:
        lines = []
        for err in e.errors():
            loc = err.get("loc", ())
            path = _fmt_loc(loc) or "(top level)"
            lines.append(f"{_source_of(path, origin)}: {path}: {_expected(err, model, loc)}")
        raise ConfigError("invalid configuration:\n  " + "\n  ".join(lines)) from None


def load_config(files: Sequence[str | Path] = (), sets: Sequence[str] = ()) -> Config:
    return load(Config, files, sets)  # type: ignore[return-value]


def load_plant(files: Sequence[str | Path] = (), sets: Sequence[str] = ()) -> PlantConfig:
    return load(PlantConfig, files, sets)  # type: ignore[return-value]


def dump_yaml(cfg: BaseModel) -> str:
    return yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False)
