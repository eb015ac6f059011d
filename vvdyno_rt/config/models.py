"""The controller's configuration: rig, vehicle and road load, controller, loop, metrics, and Config itself
(one YAML document, layered; the supervisor's limits are in config/safety.py)."""

from __future__ import annotations


import math
from typing import Annotated, Literal, Union

from pydantic import BeforeValidator, Field, ValidationInfo, model_validator

from vvdyno_rt.bus.config import CanConfig
from vvdyno_rt.units import LBF_N, MPH_MPS, PSI_PA
from vvdyno_rt.config.fields import I, Name, Q, Sign, StrictBool, StrictModel, not_bool
from vvdyno_rt.config.safety import SupervisorConfig, cross_violations, defer_safety, raise_unsafe

# --------------------------------------------------------------------------------------------------
# Rig (the dyno as the controller believes it to be)
# --------------------------------------------------------------------------------------------------
class RigConfig(StrictModel):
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
class PhysicalRoadLoad(StrictModel):
    kind: Literal["physical"] = "physical"
    crr: Q(ge=0, le=0.5) = 0.010
    cd_a_m2: Q(ge=0, le=50) = 0.70
    air_density_kg_m3: Q(ge=0.1, le=5) = 1.2


class CoastdownRoadLoad(StrictModel):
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


class VehicleConfig(StrictModel):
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
class PlantModel(StrictModel):
    """Second-order plant model P(s) = k / ((s + p1)(s + p2)) from U to w [rad/s]."""

    k: Q(ge=1e-3, le=1e7) = 2835.0
    p1: Q(ge=1e-4, le=1e4) = 5.6028
    p2: Q(ge=1e-4, le=1e4) = 0.2972


class ObserverConfig(StrictModel):
    # kalman: steady-state Kalman filters designed on the noise model (controller.sensors.* and the two powertrain
    # figures below); poles: eq. 14 with all poles at pole_rad_s (the paper's, bandwidth only)
    kind: Literal["kalman", "poles"] = "poles"
    pole_rad_s: Q(ge=1, le=1e5) = 500.0
    order: Annotated[Literal[2, 3], BeforeValidator(not_bool)] = 3  # 3 adds a torque-rate state (no lag on ramps)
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


class FeedforwardConfig(StrictModel):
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


class FeedbackConfig(StrictModel):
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
    # A band boost of the speed loop (docs/controller.md#noise-aware-layer): the speed error goes through 1 + boost_gain BP(s), BP a band-pass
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


class LimitsConfig(StrictModel):
    u_min: Q(ge=-1, le=1) = -1.0
    u_max: Q(ge=-1, le=1) = 1.0
    u_rate_per_s: Q(ge=1e-3, le=1e5) | None = None
    safe_u: Q(ge=-1, le=1) = 0.0

    @model_validator(mode="after")
    def _ordered(self) -> LimitsConfig:
        if self.u_min >= self.u_max:
            raise ValueError(f"u_min ({self.u_min}) must be below u_max ({self.u_max})")
        return self


class SensorsConfig(StrictModel):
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


class ResonanceGuardConfig(StrictModel):
    # Resonance guard (control/ringing.py, docs/controller.md#noise-aware-layer): for a controller whose feedforward filter is slow (the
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
    lobes: Annotated[int, BeforeValidator(not_bool), Field(ge=3, le=100)] = 4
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


class ControllerConfig(StrictModel):
    observer: ObserverConfig = Field(default_factory=ObserverConfig)
    feedforward: FeedforwardConfig = Field(default_factory=FeedforwardConfig)
    feedback: FeedbackConfig = Field(default_factory=FeedbackConfig)
    limits: LimitsConfig = Field(default_factory=LimitsConfig)
    sensors: SensorsConfig = Field(default_factory=SensorsConfig)
    resonance_guard: ResonanceGuardConfig = Field(default_factory=ResonanceGuardConfig)


class LoopConfig(StrictModel):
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



class MetricsConfig(StrictModel):
    derivative_cutoff_hz: Q(ge=0.01, le=1e4) = 10.0  # zero-phase low-pass for the speed derivative of eq. 5


#: a run's identity field: printable text (no control characters: it goes into the journal, the report, exports)
IdText = Annotated[str, Field(strict=True, max_length=64, pattern=r"^[^\x00-\x1f\x7f]*$")]


class RunConfig(StrictModel):
    """Who ran what (docs/run-database.md#meta): in the run's meta, every journal line, the report's header and
    every export. `run --test-id --operator --vehicle-id` set them for one run; empty: not given."""

    test_id: IdText = ""
    operator: IdText = ""
    vehicle_id: IdText = ""

    def given(self) -> dict[str, str]:
        """The fields that were given, as {name: value}."""
        return {k: v for k, v in (("test_id", self.test_id), ("operator", self.operator),
                                  ("vehicle_id", self.vehicle_id)) if v}


class Config(StrictModel):
    """The controller's configuration (one YAML document, layered)."""

    rig: RigConfig = Field(default_factory=RigConfig)
    vehicle: VehicleConfig = Field(default_factory=VehicleConfig)
    controller: ControllerConfig = Field(default_factory=ControllerConfig)
    loop: LoopConfig = Field(default_factory=LoopConfig)
    supervisor: SupervisorConfig = Field(default_factory=SupervisorConfig)
    metrics: MetricsConfig = Field(default_factory=MetricsConfig)
    can: CanConfig = Field(default_factory=CanConfig)
    run: RunConfig = Field(default_factory=RunConfig)

    @model_validator(mode="after")
    def _protective(self, info: ValidationInfo) -> Config:
        if not defer_safety(info):
            ack = set(self.supervisor.unsafe_acknowledge)
            raise_unsafe([(p, f"{m}; to run with it anyway add {k!r} to supervisor.unsafe_acknowledge")
                           for p, k, m in cross_violations(self) if k not in ack])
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
