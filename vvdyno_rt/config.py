"""Configuration: pydantic models, layered YAML files, --set overrides, errors that name file and field.

Two documents:
  * the controller config (what runs on the test cell): rig, vehicle, controller, loop, supervisor, can
  * the plant config (the emulator's truth, its own file): config/plant/*.yaml

Both load the same way: embedded defaults <- file 1 <- file 2 ... <- --set a.b.c=value (later wins).
A bad file or value raises ConfigError, whose message names the file (or --set), the dotted field
path and what was expected; the CLI turns it into exit status 2 before anything runs.
"""

from __future__ import annotations

from vvdyno_rt import errors as _errors

import math
import re
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Annotated, Any, Literal, Union

import yaml
from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, ValidationError, ValidationInfo, model_validator
from pydantic_core import PydanticCustomError

from vvdyno_rt.bus.config import CanConfig
from vvdyno_rt.units import LBF_N, MPH_MPS, PSI_PA

# Numbers are strict: a YAML int is fine for a float field (``mass_kg: 1500``), but a bool (``true``) or a
# string (``'1500'``) is never turned into a number. Every quantity has an engineering range in its Field, so
# ``mass_kg: 1e300`` is refused with the range it should be in.
Finite = Annotated[float, Field(strict=True, allow_inf_nan=False)]
PosFloat = Annotated[float, Field(strict=True, gt=0, allow_inf_nan=False)]
NonNegFloat = Annotated[float, Field(strict=True, ge=0, allow_inf_nan=False)]
StrictInt = Annotated[int, Field(strict=True)]
StrictBool = Annotated[bool, Field(strict=True)]


def Q(*, gt: float | None = None, ge: float | None = None, lt: float | None = None, le: float | None = None) -> Any:
    """A finite float within an engineering range (strict: no bool, no string)."""
    return Annotated[float, Field(strict=True, allow_inf_nan=False, gt=gt, ge=ge, lt=lt, le=le)]


def I(*, ge: int | None = None, le: int | None = None) -> Any:
    """An int within a range (strict: no bool, no float, no string)."""
    return Annotated[int, Field(strict=True, ge=ge, le=le)]


def _not_bool(v: Any) -> Any:
    if isinstance(v, bool):
        raise PydanticCustomError("strict_number", "expected a number, not a bool")
    return v


Sign = Annotated[Literal[-1, 1], BeforeValidator(_not_bool)]
Name = Annotated[str, Field(strict=True, min_length=1, max_length=200)]


ConfigError = _errors.ConfigError  # defined in vvdyno_rt/errors.py (the CLI catches it from there)


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True, frozen=False)


# --------------------------------------------------------------------------------------------------
# Rig (the dyno as the controller believes it to be)
# --------------------------------------------------------------------------------------------------
class RigConfig(_Model):
    j_dyno_kgm2: Q(ge=1e-5, le=1e4) = 0.2436
    j_trans_kgm2: Q(ge=1e-5, le=1e4) = 0.0064
    damping_nms_per_rad: Q(ge=0, le=1e3) = 0.0667
    efficiency: Q(ge=0.05, le=1) = 0.8
    swash_time_constant_s: Q(ge=1e-4, le=10) = 0.18
    dp_nominal_psi: Q(ge=10, le=10_000) = 2100.0
    # D_max chosen so that K = eta * dP * D_max / (2 pi) = 116.78 N*m per unit U (eq. 10: a K / J = 2595)
    displacement_max_cc_per_rev: Q(ge=0.1, le=10_000) = 63.34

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
    crr: Q(ge=0, le=0.5) = 0.010
    cd_a_m2: Q(ge=0, le=50) = 0.70
    air_density_kg_m3: Q(ge=0.1, le=5) = 1.2


class CoastdownRoadLoad(_Model):
    """Coastdown target coefficients F = A + B v + C v^2, in SI or in the customary units (not both)."""

    kind: Literal["coastdown"] = "coastdown"
    a_n: Q(ge=0, le=1e5) | None = None
    b_n_per_mps: Q(ge=-1e4, le=1e4) | None = None
    c_n_per_mps2: Q(ge=0, le=1e3) | None = None
    a_lbf: Q(ge=0, le=2.5e4) | None = None
    b_lbf_per_mph: Q(ge=-2e3, le=2e3) | None = None
    c_lbf_per_mph2: Q(ge=0, le=50) | None = None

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
    name: Name = "default-car"
    mass_kg: Q(ge=10, le=100_000) = 1500.0
    wheel_radius_m: Q(ge=0.05, le=3) = 0.30
    final_drive_ratio: Q(ge=0.1, le=50) = 4.0
    rotating_inertia_kgm2: Q(ge=0, le=1e4) = 0.0  # wheels + axles at the wheel, added as J / R_w^2 equivalent mass
    grade_percent: Q(ge=-30, le=30) = 0.0
    standstill_speed_mps: Q(ge=1e-3, le=10) = 0.1  # width of the smooth sign of the rolling terms near v = 0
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

    k: Q(ge=1e-3, le=1e7) = 2835.0
    p1: Q(ge=1e-4, le=1e4) = 5.6028
    p2: Q(ge=1e-4, le=1e4) = 0.2972


class ObserverConfig(_Model):
    # kalman: steady-state Kalman filters designed on the noise model (controller.sensors.* and the two powertrain
    # figures below); poles: eq. 14 with all poles at pole_rad_s (the paper's, bandwidth only)
    kind: Literal["kalman", "poles"] = "poles"
    pole_rad_s: Q(ge=1, le=1e5) = 500.0
    order: Annotated[Literal[2, 3], BeforeValidator(_not_bool)] = 3  # 3 adds a torque-rate state (no lag on ramps)
    # the vehicle torque's model (kind kalman): the powertrain follows its demand with this first-order bandwidth,
    # and the demand moves as a random walk whose change over 1 s has about this std (UDDS x 0.65 with the default
    # car: 17 N m over 1 s)
    powertrain_bandwidth_hz: Q(ge=0.01, le=1e3) = 1.6
    demand_walk_nm_per_sqrt_s: Q(ge=1e-3, le=1e5) = 17.0
    # the feedforward's filter counts the sensors' noise this many times more (std): null = J_veh / J_shaft, what a
    # dyno torque error costs the vehicle's side of the shaft above the speed loop's bandwidth (kalman.py)
    ff_noise_weight: Q(ge=1, le=1e4) | None = None
    # a gap between the two filters' torques larger than this is a real change, not noise: the feedforward's filter
    # takes the fast one's state (a step is met without the slow filter's lag). null: never
    ff_gate_nm: Q(gt=0, le=1e4) | None = 6.0


class FeedforwardConfig(_Model):
    enabled: StrictBool = True
    lambda_rad_s: Q(ge=0.1, le=1e5) = 300.0
    damping_compensation: StrictBool = True
    pressure_compensation: StrictBool = True
    k_source: Literal["model", "rig"] = "model"  # K from the feedback model (k J / p1) or from the rig's physics
    prediction_s: Q(ge=0, le=1) = 0.0  # T_veh extrapolated by this much (uses the 3rd observer state)
    # Adaptive torque gain per quadrant (pumping / motoring): moves the feedback's steady share into the
    # feedforward, so a wrong K or a mode-dependent efficiency stops costing tracking. 0 disables.
    adapt_rate_per_s: Q(ge=0, le=100) = 0.5
    adapt_limits: tuple[Q(ge=0.01, le=1), Q(ge=1, le=100)] = (0.7, 1.4)
    # Actuator inversion: "model" keeps a model of the swashplate driven by the clamped command, so a
    # saturated command stays at its limit until the model has arrived (the fastest torque step the rig can
    # make); "tustin" is eq. 16 as a linear filter (the paper's; its overdrive dies with lambda).
    inversion: Literal["model", "tustin"] = "model"


class FeedbackConfig(_Model):
    structure: Literal["series", "paper"] = "series"
    model: PlantModel = Field(default_factory=PlantModel)
    # `check` warns when the model's frequency response differs from the one of the rig's physics (rig.*) by more
    # than this fraction at any frequency (identify.model_vs_rig)
    model_check_fraction: Q(gt=0, le=10) = 0.10
    omega_n_rad_s: Q(ge=0.1, le=1e5) = 150.0
    zeta: Q(ge=0.01, le=10) = 1.0
    prewarp_rad_s: Q(ge=0.1, le=1e6) | None = None  # Tustin pre-warp frequency; default omega_n
    kp_inner: Q(ge=1e-7, le=10) = 0.001  # structure 'paper': inner proportional loop gain [U per rad/s]
    inner_model_num: Q(ge=-1e6, le=1e6) = 2.835  # structure 'paper': Gp = num / (s^2 + d1 s + d0) of eq. 11
    inner_model_den: tuple[Q(ge=-1e6, le=1e6), Q(ge=-1e6, le=1e6)] = (5.9, 4.5)
    gain_override: Q(ge=1e-6, le=1e6) | None = None  # replaces the synthesized gain (158.7 reproduces eq. 19 as printed)
    # Where the closed loop puts the model's slow (mechanical, ~0.3 rad/s) pole. null: C cancels it (the
    # paper's Youla design, T = T0 exactly), so a disturbance at the plant input decays at that pole's rate.
    slow_pole_rad_s: Q(ge=1e-4, le=1e4) | None = 5.0
    anti_windup: StrictBool = True
    # Saturation recovery: the speed error built up while U was at its limit is handed back to the feedback
    # gently (time constant recovery_tau_s, at most recovery_torque_nm of extra dyno torque) instead of being
    # removed at the feedback's own rate with a torque overshoot. 0 / null: off.
    recovery_tau_s: Q(ge=0, le=100) = 0.3
    recovery_torque_nm: Q(ge=1e-3, le=1e4) | None = 1.0
    # ... but a large speed error (a full tip-in the swashplate could not follow) is never handed back slower
    # than this time constant: the torque limit above gives way to |error| J / recovery_max_tau_s
    recovery_max_tau_s: Q(ge=1e-3, le=1e4) = 1.0
    # A band boost of the speed loop (issue 11): the speed error goes through 1 + boost_gain BP(s), BP a band-pass
    # centred at boost_hz of quality boost_q (gain 1 there, none at DC or far above): more loop gain in the band
    # where a vehicle's torque transients leave the error (1-5 Hz), and not above, where the encoder's steps are.
    # null: off. `design` includes it in the margins.
    boost_hz: Q(ge=0.05, le=100) | None = None
    boost_q: Q(ge=0.1, le=20) = 0.7
    boost_gain: Q(ge=0, le=20) = 1.0

    @model_validator(mode="after")
    def _override_needs_youla(self) -> FeedbackConfig:
        if self.gain_override is not None and self.slow_pole_rad_s is not None:
            raise ValueError("gain_override scales the cancelling (Youla) design: set slow_pole_rad_s: null with it")
        return self


class LimitsConfig(_Model):
    u_min: Q(ge=-1, le=1) = -1.0
    u_max: Q(ge=-1, le=1) = 1.0
    u_rate_per_s: Q(ge=1e-3, le=1e5) | None = None
    safe_u: Q(ge=-1, le=1) = 0.0

    @model_validator(mode="after")
    def _ordered(self) -> LimitsConfig:
        if self.u_min >= self.u_max:
            raise ValueError(f"u_min ({self.u_min}) must be below u_max ({self.u_max})")
        return self


class SensorsConfig(_Model):
    torque_sign: Sign = 1
    torque_offset_nm: Q(ge=-1e4, le=1e4) = 0.0
    # the noise model the observer is designed against (observer.kind kalman): the cell's and the encoder's
    # white noise per sample and their resolution (quantization adds step^2 / 12). A rig with a better or worse
    # cell is tuned here.
    torque_noise_std_nm: Q(ge=0, le=1e3) = 0.3
    torque_resolution_nm: Q(ge=0, le=1e3) = 0.05
    speed_noise_std_rpm: Q(ge=0, le=1e3) = 0.0
    speed_resolution_rpm: Q(ge=0, le=1e3) = 0.1
    # first-order low-pass on the speed the feedback sees [rad/s] (null: none): the encoder's resolution steps
    # would otherwise reach the swashplate through the feedback's high-frequency gain; `design` includes it
    speed_filter_rad_s: Q(ge=1, le=1e5) | None = None
    # the speed the feedback sees: "reading" (the encoder's, through speed_filter_rad_s if set) or "interval"
    # (control/interval_speed.py: the shaft's physics held inside the reading's rounding interval, +-resolution/2
    # widened by interval_margin_sigma x speed_noise_std_rpm; no low-pass, so speed_filter_rad_s must be null). It
    # assumes the encoder ROUNDS its speed; interval_pull_rad_s pulls the estimate to the reading's centre,
    # interval_bias_gain is the share of each correction learned as a torque bias (K's error, efficiencies, drag)
    speed_estimator: Literal["reading", "interval"] = "reading"
    interval_pull_rad_s: Q(gt=0, le=1e4) = 100.0
    interval_bias_gain: Q(ge=0, le=1) = 0.03
    interval_margin_sigma: Q(ge=0, le=10) = 3.0
    # first-order low-pass on the dP the controller reads (the pressure compensation, the interval estimator) [rad/s]
    # (null: none). The power unit moves dP on seconds; a dP sensor's own noise would reach the dyno torque through
    # the compensation (the plant's pressure.sensor_noise_std_psi 5 psi at 100 Hz: full band 4.63 -> 5.42 N m on the
    # default controller without it, 4.63 with it; with exact dP 3 rad/s costs 0.003)
    dp_filter_rad_s: Q(ge=0.01, le=1e5) | None = 3.0

    @model_validator(mode="after")
    def _some_noise(self) -> SensorsConfig:
        if self.torque_noise_std_nm == 0 and self.torque_resolution_nm == 0:
            raise ValueError("torque_noise_std_nm and torque_resolution_nm cannot both be 0 (the Kalman design needs a "
                             "noise; give the cell's resolution at least)")
        if self.speed_estimator == "interval":
            if self.speed_filter_rad_s is not None:
                raise ValueError(f"speed_estimator interval replaces the speed low-pass: speed_filter_rad_s must be null "
                                 f"(got {self.speed_filter_rad_s})")
            if self.speed_resolution_rpm == 0 and self.speed_noise_std_rpm == 0:
                raise ValueError("speed_estimator interval needs the encoder's interval: speed_resolution_rpm > 0 (or "
                                 "speed_noise_std_rpm > 0); with neither, use speed_estimator: reading")
        return self


class ResonanceGuardConfig(_Model):
    # Resonance guard (control/ringing.py, issue 11): for a controller whose feedforward filter is slow (the
    # noise-aware observer), which rings up a driveline mode below ~18 Hz. The cell torque in band_hz (4th-order
    # Butterworth high- and low-pass) is cut into half-cycles; `lobes` of them in a row, each peaking at
    # amplitude_nm or more and at least growth_min times the one before (a ringing that holds or grows; a torque
    # step's decays), latch the fallback: the feedforward takes its torque from an eq. 14 observer at pole_rad_s
    # (run alongside all along) and the inversion moves to lambda_rad_s (null: unchanged), blended in over
    # blend_s. 300 rad/s (the default controller's): holds 5-16 Hz modes of damping ratio 0.02 down; 1000 held 0.01
    # at 12 Hz but rang a 5 Hz one up; at 0.01 the default controller faults too (the fault is then the protection).
    # The fault (supervisor.oscillation_limit_nm) stays the hard limit, above this one.
    enabled: StrictBool = False
    band_hz: tuple[Q(ge=0.5, le=200), Q(ge=1, le=400)] = (8.0, 25.0)
    amplitude_nm: Q(gt=0, le=100) = 0.5
    lobes: Annotated[int, BeforeValidator(_not_bool), Field(ge=3, le=100)] = 4
    growth_min: Q(ge=0.3, le=2) = 0.7
    pole_rad_s: Q(ge=1, le=1e5) = 500.0
    lambda_rad_s: Q(ge=0.1, le=1e5) | None = 300.0
    blend_s: Q(ge=0, le=5) = 0.1
    # with sensors.speed_estimator interval: after a trip the feedback's speed moves (blended) from the interval
    # estimate, whose rigid-shaft model lacks the mode, to the reading through this low-pass (null: the raw reading)
    speed_filter_rad_s: Q(ge=1, le=1e5) | None = 400.0

    @model_validator(mode="after")
    def _band(self) -> ResonanceGuardConfig:
        lo, hi = self.band_hz
        if not lo < hi:
            raise ValueError(f"band_hz [{lo:g}, {hi:g}]: expected [low, high] with low below high")
        return self


class ControllerConfig(_Model):
    observer: ObserverConfig = Field(default_factory=ObserverConfig)
    feedforward: FeedforwardConfig = Field(default_factory=FeedforwardConfig)
    feedback: FeedbackConfig = Field(default_factory=FeedbackConfig)
    limits: LimitsConfig = Field(default_factory=LimitsConfig)
    sensors: SensorsConfig = Field(default_factory=SensorsConfig)
    resonance_guard: ResonanceGuardConfig = Field(default_factory=ResonanceGuardConfig)


class LoopConfig(_Model):
    rate_hz: Q(ge=10, le=20_000) = 1000.0
    trigger: Literal["timer", "frame"] = "timer"
    spin_us: Q(ge=0, le=10_000) = 0.0
    status_every_n: I(ge=1, le=1_000_000) = 10
    rt_priority: I(ge=1, le=99) = 80
    cpu_affinity: Annotated[list[I(ge=0, le=4095)], Field(max_length=4096)] | None = None
    lock_memory: StrictBool = True
    cpu_dma_latency: StrictBool = True

    @property
    def dt_s(self) -> float:
        return 1.0 / self.rate_hz


#: protective bounds of the supervisor limits: (field, unit, lower, upper). A value outside (a limit so loose
#: it no longer protects) is refused unless the field is listed in supervisor.unsafe_acknowledge.
SAFE_LIMITS: dict[str, tuple[str, float | None, float | None]] = {
    "stale_ms": ("ms", None, 1000.0),
    "overspeed_rpm": ("rpm", None, 12_000.0),
    "torque_limit_nm": ("N m", None, 10_000.0),
    "saturation_hold_s": ("s", None, 60.0),
    "saturation_duty_max": ("", None, 0.95),
    "max_consecutive_overruns": ("periods", None, 1000),
    "max_stall_periods": ("periods", None, 1000),
    "e2e_error_limit": ("errors", None, 1000),
    "e2e_window_s": ("s", 0.001, 60.0),
    "safe_ramp_per_s": ("U/s", 0.5, None),
    "cell_implausible_limit": ("frames", None, 1000),
    "cell_implausible_window_s": ("s", 0.001, 60.0),
    "cell_torque_slew_nm_per_ms": ("N m/ms", None, 1000.0),
    "cell_torque_margin_nm": ("N m", None, 200.0),
    "cell_accel_factor": ("", None, 20.0),
    "cell_speed_margin_rpm": ("rpm", None, 1000.0),
    "enable_timeout_ms": ("ms", None, 5000.0),
    "reset_max_speed_rpm": ("rpm", None, 500.0),
    "oscillation_limit_nm": ("N m", None, 200.0),
    "oscillation_window_s": ("s", None, 1.0),
    "oscillation_hold_s": ("s", None, 5.0),
}
#: what supervisor.unsafe_acknowledge may name: the limits above, plus "e2e" (can.e2e: false, or one of our
#: own messages in can.e2e_exempt), "e2e_error_rate" (e2e_error_limit / e2e_window_s above the loop rate) and
#: "control_auth" (can.control_auth: false, unauthenticated ControlRequests accepted)
UNSAFE_KEYS = (*SAFE_LIMITS, "e2e", "e2e_error_rate", "control_auth")
UnsafeKey = Literal[
    "stale_ms", "overspeed_rpm", "torque_limit_nm", "saturation_hold_s", "saturation_duty_max", "max_consecutive_overruns",
    "max_stall_periods", "e2e_error_limit", "e2e_window_s", "safe_ramp_per_s", "cell_implausible_limit",
    "cell_implausible_window_s", "cell_torque_slew_nm_per_ms", "cell_torque_margin_nm", "cell_accel_factor",
    "cell_speed_margin_rpm", "enable_timeout_ms", "reset_max_speed_rpm", "oscillation_limit_nm", "oscillation_window_s",
    "oscillation_hold_s", "e2e", "e2e_error_rate", "control_auth",
]


class SupervisorConfig(_Model):
    """Safety limits. Each has a hard range (the Field) and a protective bound (SAFE_LIMITS): a limit beyond
    its protective bound, like switching off E2E, is refused unless acknowledged in ``unsafe_acknowledge``."""

    stale_ms: Q(ge=0.1, le=1e6) = 5.0
    overspeed_rpm: Q(ge=1, le=1e6) = 6000.0
    torque_limit_nm: Q(ge=0.1, le=1e7) = 1400.0
    saturation_hold_s: Q(ge=1e-3, le=1e6) = 2.0
    # ... or saturated on more than this share of the ticks, averaged (exponentially) over saturation_hold_s: a
    # limit cycle saturating in short bursts (measured: 85-89 % of the ticks through a 12 Hz shaft with the
    # paper-literal config; at most 10 % in any 2 s of a default UDDS). Continuous saturation reaches 0.75 at
    # 1.39 x the hold, after the hold rule.
    saturation_duty_max: Q(gt=0, le=1) = 0.75
    max_consecutive_overruns: I(ge=1, le=10**9) = 20
    # one loop stall of this many periods while RUNNING (50 ms at 1 kHz; the drive's own timeout is 10 ms): fault
    max_stall_periods: I(ge=1, le=10**9) = 50
    # a loop gap (late wake-up, skipped periods, SIGSTOP) of this many periods while RUNNING: the first command
    # after it is the safe one (READY for that tick), then the controller restarts bumplessly from the shaft
    gap_safe_periods: I(ge=1, le=100) = 3
    e2e_error_limit: I(ge=1, le=10**9) = 10  # E2E errors within e2e_window_s -> fault
    e2e_window_s: Q(ge=1e-6, le=1e6) = 0.1
    safe_ramp_per_s: Q(ge=1e-6, le=1e6) | None = None  # None: step to safe U at once
    autostart: StrictBool = False
    # torque-cell plausibility (fault CELL_IMPLAUSIBLE). A cell frame is not used when its TC_Status has a bit
    # set, or when speed or torque moved further from the last used sample than a shaft can: |dT| >
    # cell_torque_slew_nm_per_ms * dt_ms + cell_torque_margin_nm (the default admits the verify response
    # procedure's near-ideal steps, ~50-100 N*m in one period, refuses a ~150 N*m one), |dw| > cell_accel_factor
    # * (torque_limit_nm + rig K) / J_shaft * dt + cell_speed_margin_rpm. Status frames, step frames and cell
    # frames the counter check rejected (replayed, conflicting counters) each fill a leaky bucket of
    # cell_implausible_limit within cell_implausible_window_s -> fault (reason status / step / sequence).
    cell_implausible_limit: I(ge=1, le=10**9) = 5
    cell_implausible_window_s: Q(ge=1e-6, le=1e6) = 1.0
    cell_torque_slew_nm_per_ms: Q(ge=1e-3, le=1e7) = 120.0
    cell_torque_margin_nm: Q(ge=0, le=1e7) = 5.0
    cell_accel_factor: Q(ge=1, le=1e6) = 2.0
    cell_speed_margin_rpm: Q(ge=0, le=1e6) = 1.0
    # RUNNING needs an authenticated enable refreshed at least this often (ControlRequest), else READY
    enable_timeout_ms: Q(ge=1, le=1e6) = 500.0
    # a FAULT reset is accepted only with the fault's cause gone and the shaft slower than this
    reset_max_speed_rpm: Q(ge=0, le=1e6) = 50.0
    # ... and, for faults without a measured cause (second controller, overrun), none seen for this long
    reset_quiet_ms: Q(ge=0, le=60_000) = 100.0
    # Tare (issue 12): at the first READY, with the shaft at rest (|w| <= tare_rest_rpm on every sample) and the
    # dyno at the safe U, the torque cell is averaged over tare_window_s before RUNNING may start; that zero
    # replaces controller.sensors.torque_offset_nm (event "tare", run meta tare_json). A zero further than
    # tare_max_offset_nm from the configured offset is fault TARE; a moving shaft skips the tare (event
    # "tare_skipped", the configured offset stays). tare: false keeps the configured offset, no wait.
    tare: StrictBool = True
    tare_window_s: Q(ge=0.01, le=60) = 1.0
    tare_rest_rpm: Q(ge=0.01, le=1000) = 2.0
    tare_max_offset_nm: Q(ge=0, le=1e4) = 5.0
    # Shaft oscillation (fault OSCILLATION): while RUNNING, the cell's torque through a 2nd-order high-pass at
    # oscillation_above_hz (clipped at 3x the limit), its RMS over oscillation_window_s (an exponential average),
    # above oscillation_limit_nm for longer than oscillation_hold_s without a break. A driveline mode our loop rings
    # up (a compliant shaft the controller does not damp: config/noise-aware.yaml on a 16 Hz shaft rings at 8 N*m
    # RMS without saturating, so no other fault catches it) drives the dyno to the safe command; a torque step (a
    # tip-in, an e-motor's 100 N*m in 10 ms) rings the high-pass for ~0.1 s and is not a fault. Normal driving
    # (paper rig, four cycles, three controllers) holds at most ~1 N*m for 0.5 s (the cell's noise alone 0.3): set
    # the limit above your powertrain's own sustained torque ripple (engine firing pulses pass a transmission),
    # which `sim`/`demo` report as cell_oscillation_max_nm. null: off (acknowledge oscillation_limit_nm).
    oscillation_limit_nm: Q(gt=0, le=1e6) | None = 4.0
    oscillation_above_hz: Q(ge=0.5, le=200) = 5.0
    oscillation_window_s: Q(ge=0.005, le=1e3) = 0.05
    oscillation_hold_s: Q(ge=0.0, le=1e3) = 0.5
    #: Protections knowingly weakened, e.g. ``[e2e, stale_ms]``: needed for ``can.e2e: false`` (or exempting
    #: one of our own messages from E2E), for a supervisor limit beyond its protective bound (SAFE_LIMITS:
    #: stale_ms <= 1000 ms, overspeed_rpm <= 12000, torque_limit_nm <= 10000, saturation_hold_s <= 60,
    #: saturation_duty_max <= 0.95,
    #: max_consecutive_overruns / max_stall_periods / e2e_error_limit <= 1000, 0.001 <= e2e_window_s <= 60,
    #: safe_ramp_per_s >= 0.5, cell_implausible_limit <= 1000, 0.001 <= cell_implausible_window_s <= 60,
    #: cell_torque_slew_nm_per_ms <= 1000, cell_torque_margin_nm <= 200, cell_accel_factor <= 20,
    #: cell_speed_margin_rpm <= 1000, enable_timeout_ms <= 5000, reset_max_speed_rpm <= 500,
    #: oscillation_limit_nm <= 200 and not null, oscillation_window_s <= 1, oscillation_hold_s <= 5),
    #: ``e2e_error_rate``
    #: for e2e_error_limit / e2e_window_s above the loop rate and ``control_auth`` for can.control_auth: false.
    #: `vvdyno-rt check` prints a WARNING for each acknowledged setting (see unsafe_settings()).
    unsafe_acknowledge: Annotated[list[UnsafeKey], Field(max_length=len(UNSAFE_KEYS))] = Field(default_factory=list)

    @model_validator(mode="after")
    def _protective(self, info: ValidationInfo) -> SupervisorConfig:
        if not _defer_safety(info):
            _raise_unsafe([(p, m) for p, m in _supervisor_violations(self, "supervisor.")])
        return self


def _defer_safety(info: ValidationInfo | None) -> bool:
    ctx = getattr(info, "context", None) if info is not None else None
    return bool(ctx and ctx.get("defer_safety"))


def _raise_unsafe(violations: list[tuple[str, str]]) -> None:
    if violations:
        raise ValueError("; ".join(f"{p}: {m}" for p, m in violations))


def _bound_text(unit: str, lo: float | None, hi: float | None) -> str:
    if lo is not None and hi is not None:
        return f"expected {lo:g} ≤ value ≤ {hi:g} {unit}"
    return f"expected ≥ {lo:g} {unit}" if lo is not None else f"expected ≤ {hi:g} {unit}"


def _supervisor_violations(s: SupervisorConfig, prefix: str, ack: Iterable[str] | None = None) -> list[tuple[str, str]]:
    """(dotted path, message) for every limit beyond its protective bound that is not acknowledged."""
    ack = set(s.unsafe_acknowledge if ack is None else ack)
    out = []
    for name, (unit, lo, hi) in SAFE_LIMITS.items():
        v = getattr(s, name)
        if name == "oscillation_limit_nm" and v is None and name not in ack:
            out.append((prefix + name, "null switches the shaft-oscillation fault off; to run without it add "
                                       f"{name!r} to supervisor.unsafe_acknowledge"))
            continue
        if v is None or name in ack:
            continue
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            out.append((prefix + name, f"{v:g} no longer protects ({_bound_text(unit, lo, hi)}); to run with it "
                                       f"anyway add {name!r} to supervisor.unsafe_acknowledge"))
    return out


def _cross_violations(cfg: Config, acknowledged: bool = False) -> list[tuple[str, str, str]]:
    """(dotted path, ack key, message) for the protections that span sections."""
    out = []
    can_cfg = cfg.can
    if not can_cfg.e2e:
        out.append(("can.e2e", "e2e", "E2E protection is off"))
    else:
        from vvdyno_rt.bus.config import OWN_MESSAGES

        own = sorted(set(can_cfg.e2e_exempt) & set(OWN_MESSAGES))
        if own:
            out.append(("can.e2e_exempt", "e2e", f"our own messages {own} exempt from E2E"))
    if not can_cfg.control_auth:
        out.append(("can.control_auth", "control_auth", "ControlRequest authentication is off: anyone on the bus "
                    "can enable the dyno and reset faults"))
    s = cfg.supervisor
    rate = s.e2e_error_limit / s.e2e_window_s
    if rate > cfg.loop.rate_hz:
        out.append(("supervisor.e2e_error_limit", "e2e_error_rate",
                    f"{s.e2e_error_limit} errors in {s.e2e_window_s:g} s tolerates {rate:g} E2E errors/s, more than "
                    f"the loop rate (loop.rate_hz {cfg.loop.rate_hz:g}): a cell whose every frame fails never faults"))
    return out


def safety_violations(cfg: Config) -> list[tuple[str, str]]:
    """(dotted path, message) for every weakened protection that is not acknowledged (empty: all fine)."""
    ack = set(cfg.supervisor.unsafe_acknowledge)
    out = _supervisor_violations(cfg.supervisor, "supervisor.")
    for path, key, msg in _cross_violations(cfg):
        if key not in ack:
            out.append((path, f"{msg}; to run with it anyway add {key!r} to supervisor.unsafe_acknowledge"))
    return out


def unsafe_settings(cfg: Config) -> list[str]:
    """One line per acknowledged unsafe setting (and autostart), for `check` warnings and the daemon's log."""
    ack = set(cfg.supervisor.unsafe_acknowledge)
    out = []
    s = cfg.supervisor
    for name, (unit, lo, hi) in SAFE_LIMITS.items():
        v = getattr(s, name)
        if name in ack and v is not None and ((lo is not None and v < lo) or (hi is not None and v > hi)):
            out.append(f"supervisor.{name} = {v:g} is beyond its protective bound ({_bound_text(unit, lo, hi)}), "
                       "acknowledged in supervisor.unsafe_acknowledge")
    for path, key, msg in _cross_violations(cfg):
        if key in ack:
            out.append(f"{path}: {msg}, acknowledged in supervisor.unsafe_acknowledge")
    if s.autostart:
        out.append("supervisor.autostart: the daemon enters RUNNING without a ControlRequest")
    return out


class MetricsConfig(_Model):
    derivative_cutoff_hz: Q(ge=0.01, le=1e4) = 10.0  # zero-phase low-pass for the speed derivative of eq. 5


class Config(_Model):
    """The controller's configuration (one YAML document, layered)."""

    rig: RigConfig = Field(default_factory=RigConfig)
    vehicle: VehicleConfig = Field(default_factory=VehicleConfig)
    controller: ControllerConfig = Field(default_factory=ControllerConfig)
    loop: LoopConfig = Field(default_factory=LoopConfig)
    supervisor: SupervisorConfig = Field(default_factory=SupervisorConfig)
    metrics: MetricsConfig = Field(default_factory=MetricsConfig)
    can: CanConfig = Field(default_factory=CanConfig)

    @model_validator(mode="after")
    def _protective(self, info: ValidationInfo) -> Config:
        if not _defer_safety(info):
            ack = set(self.supervisor.unsafe_acknowledge)
            _raise_unsafe([(p, f"{m}; to run with it anyway add {k!r} to supervisor.unsafe_acknowledge")
                           for p, k, m in _cross_violations(self) if k not in ack])
        return self

    @model_validator(mode="after")
    def _oscillation_band(self) -> Config:
        f, rate = self.supervisor.oscillation_above_hz, self.loop.rate_hz
        if f >= 0.4 * rate:
            raise ValueError(f"supervisor.oscillation_above_hz {f:g} Hz: expected below 0.4 x loop.rate_hz = "
                             f"{0.4 * rate:g} Hz (the high-pass must lie well below the loop's Nyquist frequency)")
        g = self.controller.resonance_guard
        if g.enabled:
            if g.band_hz[1] >= 0.4 * rate:
                raise ValueError(f"controller.resonance_guard.band_hz upper edge {g.band_hz[1]:g} Hz: expected below "
                                 f"0.4 x loop.rate_hz = {0.4 * rate:g} Hz")
            lim = self.supervisor.oscillation_limit_nm
            if lim is not None and g.amplitude_nm >= lim:
                raise ValueError(f"controller.resonance_guard.amplitude_nm {g.amplitude_nm:g} N m: expected below "
                                 f"supervisor.oscillation_limit_nm {lim:g} N m (the guard must act before the fault)")
        return self


# --------------------------------------------------------------------------------------------------
# Plant (emulator truth)
# --------------------------------------------------------------------------------------------------
class PlantShaft(_Model):
    j_dyno_kgm2: Q(ge=1e-5, le=1e4) = 0.2436
    j_trans_kgm2: Q(ge=1e-5, le=1e4) = 0.0064
    damping_nms_per_rad: Q(ge=0, le=1e3) = 0.0667
    # torsionally compliant shaft (off: None = rigid, eq. 1): J_trans and J_dyno joined by a spring and a damper
    # whose two-mass mode rings at this frequency [Hz]; the torque cell measures the shaft torque between them
    resonance_hz: Q(ge=5, le=50) | None = None
    resonance_damping_ratio: Q(ge=0, le=0.7) = 0.02  # of that mode (only with resonance_hz)

    @property
    def j_shaft_kgm2(self) -> float:
        return self.j_dyno_kgm2 + self.j_trans_kgm2


class PlantActuator(_Model):
    swash_time_constant_s: Q(ge=1e-4, le=10) = 0.18
    displacement_max_cc_per_rev: Q(ge=0.1, le=10_000) = 63.34
    efficiency_pumping: Q(ge=0.05, le=1) = 0.83  # dyno absorbing (T_dyno * w < 0)
    efficiency_motoring: Q(ge=0.05, le=1) = 0.77  # dyno driving
    u_min: Q(ge=-1, le=1) = -1.0
    u_max: Q(ge=-1, le=1) = 1.0
    command_timeout_ms: Q(ge=0.1, le=10_000) = 10.0  # no DynoCommand for this long -> U = 0 (the drive's own watchdog)
    # swashplate slew-rate limit |dD/dt| <= this [1/s, full displacement = 1] on the actual displacement (off: None)
    slew_rate_max_per_s: Q(ge=0.01, le=1e4) | None = None


class PlantPressure(_Model):
    nominal_psi: Q(ge=10, le=10_000) = 2100.0
    min_psi: Q(ge=10, le=10_000) = 2000.0
    max_psi: Q(ge=10, le=10_000) = 2200.0
    hpu_time_constant_s: Q(ge=1e-3, le=1e4) = 2.0  # the power unit pulls dP back to nominal
    accumulator_psi_per_kj: Q(ge=0, le=1e4) = 5.0  # dP rises with energy absorbed (charging), falls motoring
    # the dP the drive reports (DynoStatus; the controller's pressure compensation): sampled at this rate and held
    # between samples (off: None = the exact dP every step), with its own Gaussian noise (0: none)
    sensor_rate_hz: Q(ge=1, le=20_000) | None = None
    sensor_noise_std_psi: Q(ge=0, le=500) = 0.0

    @model_validator(mode="after")
    def _band(self) -> PlantPressure:
        if not (self.min_psi <= self.nominal_psi <= self.max_psi):
            raise ValueError("need min_psi <= nominal_psi <= max_psi")
        return self


class PlantTorqueCell(_Model):
    noise_std_nm: Q(ge=0, le=1e3) = 0.3
    resolution_nm: Q(ge=0, le=1e3) = 0.05
    speed_resolution_rpm: Q(ge=0, le=1e3) = 0.1
    delay_samples: I(ge=0, le=100) = 1
    sign: Sign = 1
    offset_nm: Q(ge=-1e4, le=1e4) = 0.0


class PlantPowertrain(_Model):
    time_constant_s: Q(ge=1e-7, le=100) = 0.1  # verify response: a near-ideal step (1e-6 s)
    torque_limit_nm: Q(ge=0.1, le=1e5) = 95.0


class PlantDriver(_Model):
    """PI virtual driver on the (scaled) cycle speed, as in the paper's Fig. 7."""

    cycle: Name = "udds"
    speed_scale: Q(gt=0, le=2) = 0.65
    min_speed_mps: Q(ge=0, le=50) = 1.0
    kp_n_per_mps: Q(ge=0, le=1e7) = 3000.0  # force per speed error
    ki_n_per_m: Q(ge=0, le=1e7) = 600.0
    preview_s: Q(ge=0, le=60) = 0.3  # the driver looks this far ahead on the trace


class PlantFaults(_Model):
    """Fault injection into the emulated rig (offline tests and drills); all off by default."""

    # the torque cell falls silent at this plant time [s] (for cell_silent_for_s): the supervisor's stale-sensor path
    cell_silent_from_s: Q(ge=0, le=1e7) | None = None
    cell_silent_for_s: Q(gt=0, le=1e7) = 1e7


class PlantConfig(_Model):
    """The emulator's truth model (its own YAML)."""

    shaft: PlantShaft = Field(default_factory=PlantShaft)
    actuator: PlantActuator = Field(default_factory=PlantActuator)
    pressure: PlantPressure = Field(default_factory=PlantPressure)
    torque_cell: PlantTorqueCell = Field(default_factory=PlantTorqueCell)
    powertrain: PlantPowertrain = Field(default_factory=PlantPowertrain)
    driver: PlantDriver = Field(default_factory=PlantDriver)
    vehicle: VehicleConfig | None = None  # the road the emulator compares against; None: the controller's
    seed: I(ge=0, le=2**63 - 1) = 1
    faults: PlantFaults = Field(default_factory=PlantFaults)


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


#: a config file larger than this is refused before it is parsed (ours are a few kB)
MAX_FILE_BYTES = 256 * 1024
#: deeper YAML nesting is refused (ours is 4 levels; the composer would otherwise recurse without bound)
MAX_DEPTH = 64
#: an echoed input value is cut to this many characters
MAX_ECHO = 80
#: at most this many problems are listed (then "... and N more")
MAX_ERRORS = 20


class _StructureError(yaml.YAMLError):
    """A document the strict loader refuses (alias, nesting, duplicate key): never downgraded to a string."""

    def __init__(self, line: int | None, problem: str) -> None:
        super().__init__(problem)
        self.line, self.problem = line, problem


class _StrictLoader(yaml.SafeLoader):
    """SafeLoader that refuses aliases (config files need none, and they allow "billion laughs" expansion),
    nesting deeper than MAX_DEPTH and duplicate keys at any level."""

    def __init__(self, stream: str) -> None:
        super().__init__(stream)
        self._depth = 0

    def compose_node(self, parent, index):  # type: ignore[override]
        if self.check_event(yaml.AliasEvent):
            ev = self.peek_event()
            raise _StructureError(ev.start_mark.line + 1, f"YAML aliases (*{ev.anchor}) are not allowed in config "
                                  "files: write the value out")
        self._depth += 1
        try:
            if self._depth > MAX_DEPTH:
                ev = self.peek_event()
                raise _StructureError(ev.start_mark.line + 1, f"nesting deeper than {MAX_DEPTH} levels")
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1


# YAML 1.1 (PyYAML) reads `1e300` and `1e-5` (no dot) as strings; strict numbers would then refuse them as
# text, so the strict loader reads them as floats, as YAML 1.2 does
_StrictLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
    list("-+0123456789"),
)


def _check_duplicates(node: yaml.Node, path: str) -> None:
    if isinstance(node, yaml.MappingNode):
        seen: dict[tuple[str, str], int] = {}
        for k, v in node.value:
            if not isinstance(k, yaml.ScalarNode):
                raise _StructureError(k.start_mark.line + 1, f"{path or '(top level)'}: mapping keys must be plain scalars")
            key = (k.tag, k.value)
            dotted = f"{path}.{k.value}" if path else str(k.value)
            if key in seen:
                raise _StructureError(k.start_mark.line + 1, f"duplicate key {_short(dotted)} (first at line {seen[key]})")
            seen[key] = k.start_mark.line + 1
            _check_duplicates(v, dotted)
    elif isinstance(node, yaml.SequenceNode):
        for i, v in enumerate(node.value):
            _check_duplicates(v, f"{path}[{i}]")


def _strict_yaml(text: str) -> Any:
    """Parse one YAML document strictly (see _StrictLoader); None for an empty document."""
    loader = _StrictLoader(text)
    try:
        node = loader.get_single_node()
        if node is None:
            return None
        _check_duplicates(node, "")
        return loader.construct_document(node)
    finally:
        loader.dispose()


def _short(v: Any, n: int = MAX_ECHO) -> str:
    """v as a short, printable string (control characters escaped, cut to n characters)."""
    s = v if isinstance(v, str) else repr(v)
    s = s[: n + 1]
    if not s.isprintable():
        s = "".join(c if c.isprintable() else repr(c)[1:-1] for c in s)
    return s if len(s) <= n else s[: n - 3] + "..."


def _read_yaml(path: Path) -> dict:
    try:
        with path.open("rb") as fh:
            data = fh.read(MAX_FILE_BYTES + 1)
    except OSError as e:
        raise ConfigError(f"{path}: cannot read config file: {e.strerror or e}") from None
    if len(data) > MAX_FILE_BYTES:
        raise ConfigError(f"{path}: config file larger than {MAX_FILE_BYTES // 1024} KiB")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise ConfigError(f"{path}: not UTF-8 text (byte 0x{data[e.start]:02x} at offset {e.start})") from None
    try:
        doc = _strict_yaml(text)
    except _StructureError as e:
        raise ConfigError(f"{path}:{e.line}: {e.problem}") from None
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f"{path}:{mark.line + 1}:{mark.column + 1}" if mark else str(path)
        problem = getattr(e, "problem", None) or getattr(e, "reason", None) or str(e)
        raise ConfigError(f"{where}: invalid YAML: {_short(problem, 200)}") from None
    if doc is None:
        raise ConfigError(f"empty config file: {path} (expected a mapping of sections)")
    if not isinstance(doc, dict):
        raise ConfigError(f"{path}: expected a mapping of sections at the top level, got {type(doc).__name__}")
    if not doc:
        raise ConfigError(f"empty config file: {path} (expected a mapping of sections, got {{}})")
    bad = [k for k in doc if not isinstance(k, str)]
    if bad:
        raise ConfigError(f"{path}: section names must be strings, got {_short(bad[0])}")
    return doc


def parse_set(item: str, label: str = "") -> tuple[list[str], Any]:
    """``a.b.c=value`` -> (["a", "b", "c"], value); the value is a YAML scalar/flow (strict loader), a plain
    string when it is not valid YAML. ``label`` is how errors name it (default ``--set ITEM``)."""
    label = label or f"--set {item}"
    if "=" not in item:
        raise ConfigError(f"{_short(label)}: expected dotted.path=value")
    key, raw = item.split("=", 1)
    key = key.strip()
    if not key or any(not p for p in key.split(".")):
        raise ConfigError(f"{_short(label)}: expected dotted.path=value")
    if len(raw) > MAX_FILE_BYTES:
        raise ConfigError(f"{_short(label)}: value longer than {MAX_FILE_BYTES // 1024} KiB")
    try:
        value = _strict_yaml(raw) if raw.strip() else ""
    except _StructureError as e:
        raise ConfigError(f"{_short(label)}: {e.problem}") from None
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


#: paths whose safety check also depends on other fields (their sources are named too)
RELATED = {"supervisor.e2e_error_limit": ("supervisor.e2e_window_s", "loop.rate_hz"),
           "can.e2e": ("supervisor.unsafe_acknowledge",), "can.e2e_exempt": ("supervisor.unsafe_acknowledge",),
           "can.control_auth": ("supervisor.unsafe_acknowledge",)}


def _source_of(path: str, origin: dict[str, str], related: Sequence[str] = ()) -> str:
    """Where the value at ``path`` came from: the file or --set that set it (or a parent of it); for an error
    about a whole section (a cross-field check), the sources of what was set below it."""
    if related:
        srcs = [s for s in dict.fromkeys(_source_of(q, origin) for q in (path, *related)) if s != "embedded defaults"]
        return _short(", ".join(srcs), 200) if srcs else "embedded defaults"
    path = re.sub(r"(\[\d+\])+$", "", path)  # a list element: who set the list
    probe = path
    while probe:
        if probe in origin:
            return origin[probe]
        probe = probe.rpartition(".")[0]
    below = list(dict.fromkeys(src for p, src in origin.items() if p.startswith(path + ".") or path == "(top level)"))
    if below:
        return _short(", ".join(below), 200)
    return "embedded defaults"


_BOUND_ERRORS = {"greater_than": "gt", "greater_than_equal": "ge", "less_than": "lt", "less_than_equal": "le"}


def _range_text(model: type[BaseModel], loc: Sequence[Any], ctx: dict) -> str:
    """'expected 10 ≤ value ≤ 100000' from the field's declared range (or just the violated bound)."""
    b: dict[str, Any] = {}
    fi = _field_at(model, loc)
    if fi is not None:
        for m in _constraints(fi):
            for k in ("gt", "ge", "lt", "le"):
                if getattr(m, k, None) is not None:
                    b[k] = getattr(m, k)
    if not b:
        b = {k: v for k, v in ctx.items() if k in ("gt", "ge", "lt", "le")}
    lo = f"{b['ge']:g} ≤ " if "ge" in b else (f"{b['gt']:g} < " if "gt" in b else "")
    hi = f" ≤ {b['le']:g}" if "le" in b else (f" < {b['lt']:g}" if "lt" in b else "")
    return f"expected {lo}value{hi}" if lo and hi else ("expected " + (f"{lo}value" if lo else f"value{hi}"))


def _constraints(fi: Any) -> list[Any]:
    out = list(getattr(fi, "metadata", []) or [])
    ann = getattr(fi, "annotation", None)
    for a in getattr(ann, "__args__", ()) or ():
        for m in getattr(a, "__metadata__", ()) or ():
            out.extend(getattr(m, "metadata", []) or [])
    return out


def _field_at(model: type[BaseModel], loc: Sequence[Any]) -> Any:
    if not loc or isinstance(loc[-1], int):
        return None
    cur: Any = model
    for p in loc[:-1]:
        if isinstance(p, int) or cur is None:
            return None
        if p in ("physical", "coastdown"):
            cur = PhysicalRoadLoad if p == "physical" else CoastdownRoadLoad
            continue
        fields = getattr(cur, "model_fields", None)
        if not fields or p not in fields:
            return None
        cur = _model_in(fields[p].annotation)
    fields = getattr(cur, "model_fields", None) or {}
    return fields.get(loc[-1])


def _expected(err: dict, model: type[BaseModel], loc: Sequence[Any]) -> str:
    typ = err.get("type", "")
    if typ == "extra_forbidden":
        fields = _fields_at(model, loc[:-1])
        return "unknown key" + (f" (expected one of: {', '.join(fields)})" if fields else "")
    msg = err.get("msg", "invalid value")
    if typ in _BOUND_ERRORS:
        msg = f"{msg} ({_range_text(model, loc, err.get('ctx') or {})})"
    if "input" in err and typ not in ("missing",):
        inp = err["input"]
        shown = _short(f"{inp:g}" if isinstance(inp, float) else repr(inp))
        return f"{msg}; got {shown}"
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
    *,
    set_prefix: str = "",
    check_codec: bool = False,
) -> BaseModel:
    """Embedded defaults <- each file in order <- each --set; validate; raise ConfigError on any problem.

    ``set_prefix``: how the --set items were given (``plant.`` for the plant config), for the messages.
    ``check_codec``: also build the CAN codec (DBC file, signal map, E2E exemptions) so a bad catalogue is a
    ConfigError now, not a traceback once the bus is open."""
    origin: dict[str, str] = {}
    # start from the embedded defaults as a document, so a partial override of a tagged union
    # (`--set vehicle.road_load.crr=0`) keeps its `kind`
    doc: dict = _deep_merge(model().model_dump(mode="json"), dict(base or {}), {}, "")
    for f in files:
        p = Path(f)
        doc = _deep_merge(doc, _read_yaml(p), origin, str(p))
    for item in sets:
        label = _short(f"--set {set_prefix}{item}", MAX_ECHO + 6)
        keys, value = parse_set(item, label)
        if len(keys) > MAX_DEPTH:
            raise ConfigError(f"{label}: path deeper than {MAX_DEPTH} levels")
        over: dict = {}
        cur = over
        for k in keys[:-1]:
            cur = cur.setdefault(k, {})
        cur[keys[-1]] = value
        doc = _deep_merge(doc, over, origin, label)

    def fail(problems: list[tuple[str, str]]) -> ConfigError:
        lines = [f"{_source_of(path, origin, RELATED.get(path, ()))}: {path}: {what}" for path, what in problems[:MAX_ERRORS]]
        if len(problems) > MAX_ERRORS:
            lines.append(f"... and {len(problems) - MAX_ERRORS} more")
        return ConfigError("invalid configuration:\n  " + "\n  ".join(lines))

    try:
        cfg = model.model_validate(doc, context={"defer_safety": True})
    except ValidationError as e:
        problems = []
        for err in e.errors():
            loc = err.get("loc", ())
            problems.append((_fmt_loc(loc) or "(top level)", _expected(err, model, loc)))
        raise fail(problems) from None
    if isinstance(cfg, Config):
        bad = safety_violations(cfg)
        if bad:
            raise fail(bad)
        if check_codec:
            problem = codec_problem(cfg)
            if problem:
                raise fail([problem])
    return cfg


def codec_problem(cfg: Config) -> tuple[str, str] | None:
    """(dotted path, message) when the CAN codec cannot be built from cfg.can (DBC missing, not a DBC, an
    unknown message or signal in can.signals, an unknown can.e2e_exempt / can.data_ids entry), else None."""
    import re

    from vvdyno_rt.bus.codec import Codec

    try:
        Codec(cfg.can)
    except (ValueError, OSError, KeyError) as e:
        msg = str(e)
        m = re.search(r"\bcan\.(signals\.(speed|torque)|e2e_exempt|data_ids)\b", msg)
        if m and m.group(1).startswith("signals."):
            field = "dbc" if "cannot load DBC" in msg else ("signal" if ": signal " in msg else "message")
            path = f"can.{m.group(1)}.{field}"
        elif m:
            path = "can.data_ids" if any(repr(n) in msg for n in cfg.can.data_ids) else "can.e2e_exempt"
        elif "cannot load DBC" in msg and cfg.can.dbc is None:
            for sub in ("speed", "torque"):
                if getattr(cfg.can.signals, sub).dbc is not None and str(getattr(cfg.can.signals, sub).dbc) in msg:
                    path = f"can.signals.{sub}.dbc"
                    break
            else:
                path = "can.dbc"
        else:
            path = "can.dbc"
        first = msg.strip().splitlines()[0] if msg.strip() else type(e).__name__
        return path, _short(first, 300)
    return None


def load_config(files: Sequence[str | Path] = (), sets: Sequence[str] = (), *, check_codec: bool = False) -> Config:
    return load(Config, files, sets, check_codec=check_codec)  # type: ignore[return-value]


def load_plant(files: Sequence[str | Path] = (), sets: Sequence[str] = (), *, set_prefix: str = "") -> PlantConfig:
    return load(PlantConfig, files, sets, set_prefix=set_prefix)  # type: ignore[return-value]


def dump_yaml(cfg: BaseModel) -> str:
    return yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False)
