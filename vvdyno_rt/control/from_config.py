"""The one adapter from a validated Config to the control core's plain parameters (control/params.py).

Everything the controller, the observer, the virtual vehicle and the feedback design read is taken here, once;
the core itself never sees a Config (so it imports without pydantic, YAML or python-can).
"""

from __future__ import annotations

import math

from vvdyno_rt.config import CoastdownRoadLoad, Config, VehicleConfig
from vvdyno_rt.units import G
from vvdyno_rt.control.params import (ControllerParams, FeedbackParams, FeedforwardParams, IntervalSpeedParams, LimitsParams, NoiseModel,
                     ObserverParams, ResonanceGuardParams, RoadLoadParams, VehicleParams)


def road_load(veh: VehicleConfig) -> RoadLoadParams:
    """F_road(v) in the A + B v + C v|v| form; the physical terms (C_rr, C_d A, grade) reduce to it."""
    theta = math.atan(veh.grade_percent / 100.0)
    rl = veh.road_load
    f_grade = veh.mass_kg * G * math.sin(theta)
    if isinstance(rl, CoastdownRoadLoad):
        a, b, c = rl.si()
    else:
        a = veh.mass_kg * G * rl.crr * math.cos(theta)
        b = 0.0
        c = 0.5 * rl.air_density_kg_m3 * rl.cd_a_m2
    return RoadLoadParams(a, b, c, f_grade, veh.standstill_speed_mps, veh.ratio_m_per_rad)


def vehicle(veh: VehicleConfig) -> VehicleParams:
    return VehicleParams(j_veh_kgm2=veh.j_veh_kgm2, road=road_load(veh))


def actuator(cfg: Config) -> tuple[float, float, float]:
    """(K [N*m per U], a [rad/s], b [N*m*s/rad]) the feedforward inverts: the rig's physics
    (feedforward.k_source: rig) or the feedback model's (K = k J / a, b = p_slow J)."""
    ff = cfg.controller.feedforward
    j = cfg.rig.j_shaft_kgm2
    if ff.k_source == "rig":
        return cfg.rig.k_nm_per_u, cfg.rig.a_rad_s, cfg.rig.damping_nms_per_rad
    m = cfg.controller.feedback.model
    a, bj = (m.p1, m.p2) if m.p1 >= m.p2 else (m.p2, m.p1)
    return m.k * j / a, a, bj * j


def observer(cfg: Config) -> ObserverParams:
    """The observer's parameters: eq. 14's pole-placed one, or the noise-aware Kalman filters (kalman.py) designed
    against the stated sensor noise (controller.sensors.*) and the powertrain's bandwidth."""
    from vvdyno_rt.units import RPM_RAD_S

    o, s = cfg.controller.observer, cfg.controller.sensors
    model = NoiseModel(s.torque_noise_std_nm, s.torque_resolution_nm, s.speed_noise_std_rpm * RPM_RAD_S,
                       s.speed_resolution_rpm * RPM_RAD_S, 2.0 * math.pi * o.powertrain_bandwidth_hz,
                       o.demand_walk_nm_per_sqrt_s)
    w = o.ff_noise_weight if o.ff_noise_weight is not None else cfg.vehicle.j_veh_kgm2 / cfg.rig.j_shaft_kgm2
    return ObserverParams(kind=o.kind, j_trans=cfg.rig.j_trans_kgm2, dt=cfg.loop.dt_s, pole_rad_s=o.pole_rad_s,
                          order=o.order, model=model, ff_noise_weight=max(1.0, w),
                          speed_filter_rad_s=s.speed_filter_rad_s, ff_gate_nm=o.ff_gate_nm)


def feedback(cfg: Config) -> FeedbackParams:
    f = cfg.controller.feedback
    return FeedbackParams(
        structure=f.structure, model_k=f.model.k, model_p1=f.model.p1, model_p2=f.model.p2,
        omega_n_rad_s=f.omega_n_rad_s, zeta=f.zeta, prewarp_rad_s=f.prewarp_rad_s, kp_inner=f.kp_inner,
        inner_model_num=f.inner_model_num, inner_model_den=tuple(f.inner_model_den),
        gain_override=f.gain_override, slow_pole_rad_s=f.slow_pole_rad_s, anti_windup=f.anti_windup,
        recovery_tau_s=f.recovery_tau_s, recovery_torque_nm=f.recovery_torque_nm,
        recovery_max_tau_s=f.recovery_max_tau_s, speed_filter_rad_s=cfg.controller.sensors.speed_filter_rad_s,
        boost_hz=f.boost_hz, boost_q=f.boost_q, boost_gain=f.boost_gain,
    )


def controller(cfg: Config) -> ControllerParams:
    c = cfg.controller
    k, a, b = actuator(cfg)
    ff = c.feedforward
    lim = c.limits
    return ControllerParams(
        dt_s=cfg.loop.dt_s,
        j_shaft_kgm2=cfg.rig.j_shaft_kgm2,
        dp_nominal_pa=cfg.rig.dp_nominal_pa,
        vehicle=vehicle(cfg.vehicle),
        observer=observer(cfg),
        feedforward=FeedforwardParams(
            k_nm_per_u=k, a_rad_s=a, damping_nms_per_rad=b, lambda_rad_s=ff.lambda_rad_s,
            damping_compensation=ff.damping_compensation, pressure_compensation=ff.pressure_compensation,
            enabled=ff.enabled, inversion=ff.inversion,
            prediction_s=ff.prediction_s if c.observer.order == 3 else 0.0,
            adapt_rate_per_s=ff.adapt_rate_per_s, adapt_limits=tuple(ff.adapt_limits),
        ),
        feedback=feedback(cfg),
        limits=LimitsParams(lim.u_min, lim.u_max, lim.u_rate_per_s, lim.safe_u),
        torque_sign=float(c.sensors.torque_sign),
        torque_offset_nm=c.sensors.torque_offset_nm,
        resonance_guard=resonance_guard(cfg),
        speed_interval=speed_interval(cfg),
        dp_filter_rad_s=c.sensors.dp_filter_rad_s,
    )


def speed_interval(cfg: Config) -> IntervalSpeedParams | None:
    from vvdyno_rt.units import RPM_RAD_S

    s = cfg.controller.sensors
    if s.speed_estimator != "interval":
        return None
    return IntervalSpeedParams(resolution_rad_s=s.speed_resolution_rpm * RPM_RAD_S,
                               noise_std_rad_s=s.speed_noise_std_rpm * RPM_RAD_S, margin_sigma=s.interval_margin_sigma,
                               pull_rad_s=s.interval_pull_rad_s, bias_gain=s.interval_bias_gain)


def resonance_guard(cfg: Config) -> ResonanceGuardParams | None:
    g = cfg.controller.resonance_guard
    if not g.enabled:
        return None
    return ResonanceGuardParams(band_hz=(float(g.band_hz[0]), float(g.band_hz[1])), amplitude_nm=g.amplitude_nm, lobes=int(g.lobes),
                                growth_min=g.growth_min,
                                pole_rad_s=g.pole_rad_s, lambda_rad_s=g.lambda_rad_s, blend_s=g.blend_s,
                                speed_filter_rad_s=g.speed_filter_rad_s)


def design(cfg: Config, *, delay_samples: int = 1):  # noqa: ANN201 - a control.design.FeedbackDesign
    """The feedback design of a Config (control/design.py synthesize on its feedback parameters)."""
    from vvdyno_rt.control.design import synthesize

    return synthesize(feedback(cfg), cfg.loop.dt_s, delay_samples=delay_samples)
