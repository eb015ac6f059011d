"""The control core's parameters as plain frozen dataclasses: what the controller, the observer, the virtual
vehicle and the feedback design read, and nothing else. No pydantic, no YAML, no CAN: the core is built from
these (``control/from_config.py`` is the one adapter from a validated :class:`vvdyno_rt.config.Config`), so it
imports and tests with numpy alone.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class RoadLoadParams:
    """F_road(v) = A sgn~(v) + B v + C v|v| + F_grade at the wheel; the shaft sees T = ratio F (v = ratio w)."""

    a_n: float
    b_n_per_mps: float
    c_n_per_mps2: float
    f_grade_n: float
    v_eps_mps: float  # width of the smooth sign (tanh) near v = 0
    ratio_m_per_rad: float


@dataclass(frozen=True, slots=True)
class VehicleParams:
    j_veh_kgm2: float  # equivalent vehicle inertia at the transmission output shaft (eq. 4)
    road: RoadLoadParams


@dataclass(frozen=True)
class NoiseModel:
    """The stated model the filter is designed against (all SI)."""

    torque_noise_std_nm: float  # the cell's white noise, per sample
    torque_resolution_nm: float  # the cell's quantization step (adds step^2 / 12)
    speed_noise_std_rad_s: float  # the encoder's white noise, per sample
    speed_resolution_rad_s: float  # the encoder's quantization step (adds step^2 / 12)
    powertrain_bandwidth_rad_s: float  # the vehicle's torque follows its demand with this first-order bandwidth
    demand_walk_nm_per_sqrt_s: float  # the demand's random walk: its change over 1 s has about this std

    @property
    def torque_var(self) -> float:
        return self.torque_noise_std_nm**2 + self.torque_resolution_nm**2 / 12.0

    @property
    def speed_var(self) -> float:
        return self.speed_noise_std_rad_s**2 + self.speed_resolution_rad_s**2 / 12.0


@dataclass(frozen=True)
class ObserverParams:
    """Everything the observer needs, in plain numbers (built from the Config by from_config)."""

    kind: str  # "kalman" | "poles"
    j_trans: float
    dt: float
    pole_rad_s: float = 500.0  # poles
    order: int = 3  # poles
    model: NoiseModel | None = None  # kalman
    ff_noise_weight: float = 1.0  # kalman
    ff_gate_nm: float | None = None  # kalman: the feedforward filter takes the fast one's state beyond this gap
    speed_filter_rad_s: float | None = None  # the feedback's speed low-pass (both kinds)


@dataclass(frozen=True, slots=True)
class FeedforwardParams:
    k_nm_per_u: float  # the torque per unit U the inversion assumes (model or rig, see from_config.actuator)
    a_rad_s: float  # swashplate pole
    damping_nms_per_rad: float
    lambda_rad_s: float
    damping_compensation: bool = True
    pressure_compensation: bool = True
    enabled: bool = True
    inversion: str = "model"  # "model" | "tustin"
    prediction_s: float = 0.0  # T_veh extrapolated by this much (order-3 observer only)
    adapt_rate_per_s: float = 0.5
    adapt_limits: tuple[float, float] = (0.7, 1.4)


@dataclass(frozen=True, slots=True)
class FeedbackParams:
    """The feedback design's inputs (control/design.py synthesize)."""

    structure: str = "series"  # "series" | "paper"
    model_k: float = 2835.0  # P(s) = k / ((s + p1)(s + p2)), U -> w [rad/s]
    model_p1: float = 5.6028
    model_p2: float = 0.2972
    omega_n_rad_s: float = 150.0
    zeta: float = 1.0
    prewarp_rad_s: float | None = None
    kp_inner: float = 0.001
    inner_model_num: float = 2.835
    inner_model_den: tuple[float, float] = (5.9, 4.5)
    gain_override: float | None = None
    slow_pole_rad_s: float | None = 5.0
    anti_windup: bool = True
    recovery_tau_s: float = 0.3
    recovery_torque_nm: float | None = 1.0
    recovery_max_tau_s: float = 1.0
    speed_filter_rad_s: float | None = None  # the low-pass on the speed the feedback sees (controller.sensors)
    boost_hz: float | None = None  # the band boost on the speed error (design.py boost_tf; None: off)
    boost_q: float = 0.7
    boost_gain: float = 1.0


@dataclass(frozen=True, slots=True)
class LimitsParams:
    u_min: float = -1.0
    u_max: float = 1.0
    u_rate_per_s: float | None = None
    safe_u: float = 0.0


@dataclass(frozen=True, slots=True)
class ResonanceGuardParams:
    """The resonance guard (control/ringing.py): trip on the cell's ringing, then the fast feedforward path."""

    band_hz: tuple[float, float] = (8.0, 25.0)
    amplitude_nm: float = 0.5
    lobes: int = 4
    growth_min: float = 0.7
    pole_rad_s: float = 500.0  # the fallback's eq. 14 observer (order 3)
    lambda_rad_s: float | None = 300.0  # the fallback's inversion bandwidth (None: unchanged)
    blend_s: float = 0.1
    speed_filter_rad_s: float | None = 400.0  # the fallback's feedback speed (with the interval estimator only)


@dataclass(frozen=True, slots=True)
class IntervalSpeedParams:
    """The interval speed estimator (control/interval_speed.py): the feedback's speed from a rounding encoder."""

    resolution_rad_s: float  # the encoder's step r: the true speed is within r / 2 of the reading
    noise_std_rad_s: float = 0.0  # the encoder's own noise, widening the interval by margin_sigma x this
    margin_sigma: float = 3.0
    pull_rad_s: float = 100.0  # the estimate's pull to the reading's centre
    bias_gain: float = 0.03  # the share of each clamp correction learned as a torque bias


@dataclass(frozen=True, slots=True)
class ControllerParams:
    dt_s: float
    j_shaft_kgm2: float
    dp_nominal_pa: float
    vehicle: VehicleParams
    observer: ObserverParams
    feedforward: FeedforwardParams
    feedback: FeedbackParams
    limits: LimitsParams
    torque_sign: float = 1.0
    torque_offset_nm: float = 0.0
    resonance_guard: ResonanceGuardParams | None = None  # None: off
    dp_filter_rad_s: float | None = None  # the low-pass on the dP the controller reads (None: none)
    speed_interval: IntervalSpeedParams | None = None  # None: the feedback sees the observer's w_fb (the reading, low-passed if so set)
