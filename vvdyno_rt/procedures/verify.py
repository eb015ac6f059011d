"""Dynamometer verification procedures (after 40 CFR part 1066 subpart C), run on the offline closed loop.

Pure functions over `sim.run`: each builds its vehicle-torque profile, runs the controller against the
plant emulator, measures on the emulator's truth and returns a JSON-able dict with every result next to
its tolerance (the regulation's and our tighter goal).

  inertia    (§1066.265)  constant vehicle torque, 10->40 mph and 40->10 mph at 1, 2, 3 ... mph/s up to what
                          the dyno (and the test's powertrain limit) can hold; five runs each (noise seeds).
                          error = mean emulated acceleration over the window (true shaft speed, crossing
                          times) against the mean of F/M_eff, F = T_veh/ratio - F_road,target(v(t)).
  coastdown  (§1066.270)  T_veh = 0 from ~80 mph (or what the overspeed limit allows) to <= 10 mph; per
                          10 mph band F_meas = M_eff dv/dt against the target F = A + B v + C v^2 averaged
                          over the band the way a coastdown measures it (band mean).
  response   (§1066.245)  a step in vehicle torque (coast -> the torque for a given acceleration, and back);
                          settling time of the dyno's applied torque T_dyno into +-10 % (of the step) of its
                          final equilibrium value, and its steady-state error against the ideal
                          T_dyno* = -(1 - J_shaft/J_veh) T_veh - (J_shaft/J_veh) T_drag(w).

Runs are recorded, concatenated, in one run database per invocation (`Recorder`): `meta` mode
verify-<kind>, the configs, `segments_json` (tick ranges and labels), `verify_json` (the full result);
`events` mark each segment.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np


from vvdyno_rt.config import Config, PlantConfig
from vvdyno_rt.control.from_config import actuator as actuator_params
from vvdyno_rt.control.vehicle import RoadLoad
from vvdyno_rt.flags import SATURATED
from vvdyno_rt.units import MPH_MPS, RPM_RAD_S
from vvdyno_rt.procedures.runner import OFFLINE, Profile, Recorder, Runner, VerifyError, crossing, plant_variant

# tolerances: (regulation, goal)
INERTIA_TOL_PCT = (1.0, 0.25)  # §1066.265: +-1.0 % of the expected acceleration
COASTDOWN_TOL_PCT = (1.0, 1.0)  # §1066.270(d)(1): +-1.0 % of F_target or +-9.0 N (2.0 lbf), whichever is greater
COASTDOWN_TOL_FLOOR_N = 9.0
RESPONSE_TOL_S = (0.100, 0.050)  # §1066.245: settling time < 100 ms

SLEW_SHARE = 0.8  # response: the default top rate is where the swashplate slew alone takes 80 % of the limit
DEFAULT_MARGIN = 0.85  # share of the rig's nominal K * |U| the procedures plan to use (pressure band, headroom)


# --------------------------------------------------------------------------------------------------
# Rig envelope
# --------------------------------------------------------------------------------------------------
def envelope(cfg: Config, v_lo_mph: float = 10.0, v_hi_mph: float = 40.0, margin: float = DEFAULT_MARGIN,
             powertrain_limit_nm: float | None = None) -> dict:
    """Highest constant acceleration / deceleration [mph/s] the configured vehicle can be given on this dyno
    over v_lo..v_hi, from the rig's nominal torque per unit U (config) times |U| limits times `margin`,
    and (if given) the powertrain's torque limit. The dyno's hydraulic torque K D must supply
    (J_veh - J_shaft) dw/dt + T_drag(w) - b w absorbing (accelerating), (J_veh - J_shaft)|dw/dt| - T_drag + b w
    motoring (decelerating)."""
    veh, rig = cfg.vehicle, cfg.rig
    lim = cfg.controller.limits
    r = veh.ratio_m_per_rad
    j_veh, j_sh = veh.j_veh_kgm2, rig.j_shaft_kgm2
    b = rig.damping_nms_per_rad
    road = RoadLoad.from_config(veh)
    k = rig.k_nm_per_u
    cap_abs = margin * k * abs(min(lim.u_min, 0.0))  # absorbing (w > 0: D < 0)
    cap_mot = margin * k * max(lim.u_max, 0.0)
    vs = np.linspace(v_lo_mph, v_hi_mph, 61) * MPH_MPS
    ws = vs / r
    drag = np.array([road.torque(w) for w in ws])
    j_eff = j_veh - j_sh
    # per 1 rad/s^2: need = j_eff * aw + drag - b w (acc) <= cap_abs ; j_eff * aw - drag + b w <= cap_mot
    aw_acc = float(np.min((cap_abs - drag + b * ws) / j_eff))
    aw_dec = float(np.min((cap_mot + drag - b * ws) / j_eff))
    out = {
        "k_nm_per_u": k, "margin": margin, "capacity_absorbing_nm": cap_abs, "capacity_motoring_nm": cap_mot,
        "j_veh_kgm2": j_veh, "j_shaft_kgm2": j_sh, "j_shaft_over_j_veh": j_sh / j_veh, "ratio_m_per_rad": r,
        "window_mph": [v_lo_mph, v_hi_mph],
        "dyno_max_accel_mph_s": max(aw_acc, 0.0) * r / MPH_MPS,
        "dyno_max_decel_mph_s": max(aw_dec, 0.0) * r / MPH_MPS,
        "steady_max_speed_mph": _steady_max_speed(cfg, cap_abs),
        "overspeed_mph": cfg.supervisor.overspeed_rpm * RPM_RAD_S * r / MPH_MPS,
    }
    acc, dec = out["dyno_max_accel_mph_s"], out["dyno_max_decel_mph_s"]
    if powertrain_limit_nm is not None:
        # |T_veh| = J_veh |dw/dt| +- T_drag within the limit over the window
        pt_acc = float(np.min((powertrain_limit_nm - drag) / j_veh)) * r / MPH_MPS
        pt_dec = float(np.min((powertrain_limit_nm + drag) / j_veh)) * r / MPH_MPS
        out["powertrain_limit_nm"] = powertrain_limit_nm
        out["powertrain_max_accel_mph_s"] = max(pt_acc, 0.0)
        out["powertrain_max_decel_mph_s"] = max(pt_dec, 0.0)
        acc, dec = min(acc, pt_acc), min(dec, pt_dec)
    out["max_accel_mph_s"] = max(acc, 0.0)
    out["max_decel_mph_s"] = max(dec, 0.0)
    return out


def slew_floor(cfg: Config, v0_mph: float, rate_mph_s: float, band: float = 0.10) -> dict:
    """The rig's physical lower bound on the response settling time of a vehicle-torque step from cruise at v0
    to the torque of `rate_mph_s` (rise) and back (fall): the swashplate at full command (|U| at its limit,
    first order 1/a) moving from the ideal displacement before the step to within `band` of the step from the
    one after. From the controller's model of the rig (K, a, b at nominal dP); no controller can settle
    faster. inf when the final displacement is beyond the command limits."""
    veh = cfg.vehicle
    lim = cfg.controller.limits
    k, a, b = actuator_params(cfg)
    r = veh.ratio_m_per_rad
    road = RoadLoad.from_config(veh)
    c = cfg.rig.j_shaft_kgm2 / veh.j_veh_kgm2
    w0 = v0_mph * MPH_MPS / r
    t_base = road.force(v0_mph * MPH_MPS) * r
    d_t = veh.effective_mass_kg * rate_mph_s * MPH_MPS * r
    drag = road.torque(w0)

    def x_of(t_veh: float) -> float:
        return (-(1.0 - c) * t_veh - c * drag + b * w0) / k

    x0, x1 = x_of(t_base), x_of(t_base + d_t)

    def t_move(xs: float, xe: float) -> float:
        x_lim = lim.u_max if xe > xs else lim.u_min
        xb = xe - band * (xe - xs)
        if (xe - x_lim) * (xs - x_lim) <= 0.0 or abs(xb - x_lim) < 1e-12:
            return math.inf
        return math.log((xs - x_lim) / (xb - x_lim)) / a

    return {"rise_s": t_move(x0, x1), "fall_s": t_move(x1, x0), "x_cruise": x0, "x_step": x1}


def slew_limited_rate(cfg: Config, v0_mph: float, within_s: float, band: float = 0.10,
                      cap_mph_s: float = math.inf, step: float = 0.1) -> float:
    """The highest rate on a `step` mph/s grid (<= cap) whose torque step the swashplate can settle (both
    edges) within `within_s` at full command; 0 if none."""
    best = 0.0
    n = 1
    while n * step <= cap_mph_s + 1e-9:
        f = slew_floor(cfg, v0_mph, n * step, band)
        if max(f["rise_s"], f["fall_s"]) > within_s:
            break
        best = round(n * step, 6)
        n += 1
    return best


def _steady_max_speed(cfg: Config, cap_abs: float) -> float:
    """Highest speed [mph] at which the dyno can hold the road load steadily (T_drag - b w <= capacity)."""
    road = RoadLoad.from_config(cfg.vehicle)
    r = cfg.vehicle.ratio_m_per_rad
    b = cfg.rig.damping_nms_per_rad
    v_max = 0.0
    for mph in np.arange(1.0, 200.0, 0.5):
        w = mph * MPH_MPS / r
        if road.torque(w) - b * w > cap_abs:
            break
        v_max = float(mph)
    return v_max


def rates_up_to(max_rate: float) -> list[float]:
    """1, 2, 3 ... mph/s up to max_rate; a single fractional rate (0.25 steps) when the vehicle cannot do 1."""
    n = int(math.floor(max_rate + 1e-9))
    if n >= 1:
        return [float(i) for i in range(1, n + 1)]
    q = math.floor(max_rate * 4 + 1e-9) / 4
    return [q] if q >= 0.25 else []


# --------------------------------------------------------------------------------------------------
# Helpers on traces
# --------------------------------------------------------------------------------------------------
def _ideal_time(road: RoadLoad, m_eff: float, f_veh: float, v0: float, v1: float, dt: float = 0.01,
                t_max: float = 1200.0) -> float:
    """Time for the ideal vehicle (M dv/dt = f_veh - F_road(v)) to go from v0 to v1; inf if it never does."""
    v, t = v0, 0.0
    up = v1 > v0
    while t < t_max:
        if (v >= v1) if up else (v <= v1):
            return t
        k1 = (f_veh - road.force(v)) / m_eff
        k2 = (f_veh - road.force(v + dt * k1)) / m_eff
        v += 0.5 * dt * (k1 + k2)
        t += dt
    return math.inf


# --------------------------------------------------------------------------------------------------
# §1066.265 acceleration and deceleration (inertia)
# --------------------------------------------------------------------------------------------------
def inertia(cfg: Config, pc: PlantConfig, *, rates: Sequence[float] | None = None,
            decel_rates: Sequence[float] | None = None, runs: int = 5, seed0: int | None = None,
            v_lo_mph: float = 10.0, v_hi_mph: float = 40.0, margin: float = DEFAULT_MARGIN,
            powertrain_limit_nm: float | None = None, ramp_s: float = 1.0, settle_s: float = 2.0,
            recorder: Recorder | None = None, runner: Runner | None = None) -> dict:
    """Constant vehicle torque, accelerate v_lo -> v_hi and decelerate v_hi -> v_lo at each rate, `runs` seeds.

    rates / decel_rates: mph/s (default 1, 2, ... up to the envelope). powertrain_limit_nm: the powertrain
    limit configured for the test (default: high enough that the dyno is the limit)."""
    runner = runner or OFFLINE
    veh = cfg.vehicle
    r = veh.ratio_m_per_rad
    m_eff = veh.effective_mass_kg
    road = RoadLoad.from_config(veh)
    env = envelope(cfg, v_lo_mph, v_hi_mph, margin, powertrain_limit_nm)
    acc_rates = list(rates) if rates is not None else rates_up_to(env["max_accel_mph_s"])
    dec_rates = list(decel_rates) if decel_rates is not None else (
        list(rates) if rates is not None else rates_up_to(env["max_decel_mph_s"]))
    vs = np.linspace(v_lo_mph, v_hi_mph, 61) * MPH_MPS
    f_road_mean = float(np.mean([road.force(v) for v in vs]))
    # the powertrain limit for the test: enough for every planned rate (+25 %), unless configured
    need = [abs((m_eff * a * MPH_MPS + f_road_mean) * r) for a in acc_rates] + \
           [abs((-m_eff * a * MPH_MPS + f_road_mean) * r) for a in dec_rates]
    pt_limit = powertrain_limit_nm if powertrain_limit_nm is not None else max(
        [pc.powertrain.torque_limit_nm] + [1.25 * x + 5.0 for x in need])
    seed0 = pc.seed if seed0 is None else seed0
    dt = cfg.loop.dt_s
    results = []
    notes = []
    if not acc_rates and not dec_rates:
        notes.append(f"{veh.name}: the dyno cannot hold even 0.25 mph/s over {v_lo_mph:g}-{v_hi_mph:g} mph "
                     f"(envelope {env['max_accel_mph_s']:.2f} / {env['max_decel_mph_s']:.2f} mph/s)")
    if rates is None and (0 < len(acc_rates) and acc_rates[0] < 1 or 0 < len(dec_rates) and dec_rates[0] < 1):
        notes.append(f"{veh.name}: the dyno cannot hold 1 mph/s over {v_lo_mph:g}-{v_hi_mph:g} mph in every direction "
                     f"(envelope accel {env['max_accel_mph_s']:.2f}, decel {env['max_decel_mph_s']:.2f} mph/s); "
                     "a fractional rate is tested instead")
    if rates is not None:
        for a in acc_rates:
            if a > env["max_accel_mph_s"] + 1e-9:
                notes.append(f"accel {a:g} mph/s is beyond the envelope ({env['max_accel_mph_s']:.2f} mph/s)")
        for a in dec_rates:
            if a > env["max_decel_mph_s"] + 1e-9:
                notes.append(f"decel {a:g} mph/s is beyond the envelope ({env['max_decel_mph_s']:.2f} mph/s)")
    plan = [("accel", a) for a in acc_rates] + [("decel", a) for a in dec_rates]
    for direction, rate in plan:
        up = direction == "accel"
        # the torque is ramped in over ramp_s (a step at t = 0 from a standing swashplate would throw the
        # shaft off w_v before the dyno can follow); the window starts settle_s after the ramp
        pre_mph = max(1.0, rate * (0.5 * ramp_s + settle_s))
        if up:
            v0, v_from, v_to = max(v_lo_mph - pre_mph, 1.0), v_lo_mph, v_hi_mph
            f_veh = m_eff * rate * MPH_MPS + f_road_mean
        else:
            v0, v_from, v_to = v_hi_mph + pre_mph, v_hi_mph, v_lo_mph
            f_veh = -m_eff * rate * MPH_MPS + f_road_mean
        t_veh_cmd = f_veh * r
        t_ideal = _ideal_time(road, m_eff, f_veh, v0 * MPH_MPS, v_to * MPH_MPS)
        if not math.isfinite(t_ideal):
            raise VerifyError(f"{direction} {rate:g} mph/s: the vehicle never reaches {v_to:g} mph with T_veh = {t_veh_cmd:.1f} N m")
        duration = 1.15 * t_ideal + 1.5
        run_res = []
        for i in range(runs):
            seed = seed0 + i
            p = plant_variant(pc, seed=seed, torque_limit_nm=pt_limit)
            s = runner.segment(cfg, p, v0 * MPH_MPS, duration, Profile("ramp", t_veh_cmd, ramp_s=ramp_s),
                               "verify-inertia")
            m = _inertia_measure(cfg, s, v_from * MPH_MPS, v_to * MPH_MPS, up)
            m["seed"] = seed
            run_res.append(m)
            if recorder:
                recorder.add(f"{direction} {rate:g} mph/s seed {seed}", s,
                             {"direction": direction, "rate_mph_s": rate, "seed": seed, "t_veh_nm": t_veh_cmd}, dt)
        errs = np.array([x["error_pct"] for x in run_res], dtype=float)
        worst = float(np.nanmax(np.abs(errs))) if np.any(np.isfinite(errs)) else math.nan
        ok = bool(np.all(np.isfinite(errs)))
        results.append({
            "direction": direction, "rate_mph_s": rate, "t_veh_nm": t_veh_cmd, "start_mph": v0,
            "window_mph": [v_from, v_to], "runs": run_res,
            "mean_error_pct": float(np.mean(errs)) if ok else math.nan,
            "max_abs_error_pct": worst,
            "tolerance_pct": INERTIA_TOL_PCT[0], "goal_pct": INERTIA_TOL_PCT[1],
            "pass": ok and worst <= INERTIA_TOL_PCT[0],
            "goal_met": ok and worst <= INERTIA_TOL_PCT[1],
        })
    return {
        "kind": "inertia", "procedure": "40 CFR 1066.265 (acceleration and deceleration verification)",
        "vehicle": veh.name, "effective_mass_kg": m_eff, "envelope": env, "powertrain_limit_nm": pt_limit,
        "powertrain_time_constant_s": pc.powertrain.time_constant_s, "runs_per_rate": runs,
        "tolerance": {"regulation_pct": INERTIA_TOL_PCT[0], "goal_pct": INERTIA_TOL_PCT[1],
                      "criterion": "every run's |error| (mean emulated accel vs mean F/M_eff over the window)"},
        "results": results, "notes": notes,
        "pass": bool(results) and all(x["pass"] for x in results),
        "goal_met": bool(results) and all(x["goal_met"] for x in results),
    }


def _inertia_measure(cfg: Config, s: dict[str, np.ndarray], v_from: float, v_to: float, up: bool) -> dict:
    veh = cfg.vehicle
    r = veh.ratio_m_per_rad
    road = RoadLoad.from_config(veh)
    t = s["t_s"]
    v = s["w_true_rad_s"] * r
    t1, i1 = crossing(t, v, v_from, up)
    t2, i2 = crossing(t, v, v_to, up, max(i1, 0))
    if i1 < 0 or i2 < 0 or not t2 > t1:
        return {"a_meas_mps2": math.nan, "a_target_mps2": math.nan, "error_pct": math.nan, "window_s": math.nan,
                "note": "the window was not crossed"}
    a_meas = (v_to - v_from) / (t2 - t1)
    sel = slice(i1, i2)
    # the force recorded at row k acted over the step before it; a_target at the sample instants
    f_road = road.force_array(v[sel])
    a_t = (s["t_veh_true_nm"][sel] / r - f_road) / veh.effective_mass_kg
    a_target = float(np.mean(a_t))
    flags = s["flags"][sel].astype(np.int64)
    return {
        "a_meas_mps2": a_meas, "a_target_mps2": a_target,
        "a_meas_mph_s": a_meas / MPH_MPS, "a_target_mph_s": a_target / MPH_MPS,
        "error_pct": 100.0 * (a_meas - a_target) / a_target, "window_s": t2 - t1,
        "u_max_abs": float(np.max(np.abs(s["u"][sel]))), "u_saturated_fraction": float(np.mean((flags & SATURATED) != 0)),
        "speed_track_rms_rpm": float(np.sqrt(np.mean((s["w_rad_s"][sel] - s["w_v_rad_s"][sel]) ** 2)) / RPM_RAD_S),
    }


# --------------------------------------------------------------------------------------------------
# §1066.270 coastdown
# --------------------------------------------------------------------------------------------------
def coastdown(cfg: Config, pc: PlantConfig, *, v_top_mph: float = 80.0, v_end_mph: float = 10.0,
              band_mph: float = 10.0, runs: int = 1, seed0: int | None = None, pre_mph: float = 5.0,
              speed_margin: float = 0.95, recorder: Recorder | None = None,
              runner: Runner | None = None) -> dict:
    """Coast (T_veh = 0) from v_top (+pre_mph, bumpless) to below v_end; force per band vs the target."""
    runner = runner or OFFLINE
    veh = cfg.vehicle
    r = veh.ratio_m_per_rad
    m_eff = veh.effective_mass_kg
    road = RoadLoad.from_config(veh)
    notes = []
    v_lim_mph = speed_margin * cfg.supervisor.overspeed_rpm * RPM_RAD_S * r / MPH_MPS
    top = v_top_mph
    if top + pre_mph > v_lim_mph:
        top = math.floor((v_lim_mph - pre_mph) / band_mph) * band_mph + (v_end_mph % band_mph)
        top = min(top, v_top_mph)
        notes.append(f"start limited by the overspeed limit ({cfg.supervisor.overspeed_rpm:g} rpm = "
                     f"{v_lim_mph / speed_margin:.1f} mph; using {speed_margin:.0%} of it): bands from {top:g} mph")
    if top - band_mph < v_end_mph - 1e-9:
        raise VerifyError(f"coastdown: the rig's speed limit ({v_lim_mph:.1f} mph) leaves no {band_mph:g} mph band above {v_end_mph:g} mph")
    edges = [float(x) for x in np.arange(top, v_end_mph - 1e-9, -band_mph)]
    if edges[-1] > v_end_mph + 1e-9:
        edges.append(v_end_mph)
    v0 = top + pre_mph
    t_ideal = _ideal_time(road, m_eff, 0.0, v0 * MPH_MPS, (edges[-1] - 1.0) * MPH_MPS)
    if not math.isfinite(t_ideal):
        raise VerifyError("coastdown: the vehicle does not slow down (no road load?)")
    duration = 1.3 * t_ideal + 2.0  # room for a dyno that emulates too little road load
    seed0 = pc.seed if seed0 is None else seed0
    dt = cfg.loop.dt_s
    bands: dict[tuple[float, float], list[dict]] = {}
    for i in range(runs):
        seed = seed0 + i
        s = runner.segment(cfg, plant_variant(pc, seed=seed), v0 * MPH_MPS, duration, Profile("const", 0.0),
                           "verify-coastdown")
        if recorder:
            recorder.add(f"coastdown seed {seed}", s, {"seed": seed, "start_mph": v0}, dt)
        t = s["t_s"]
        v = s["w_true_rad_s"] * r
        start = 0
        for hi, lo in zip(edges[:-1], edges[1:]):
            t_hi, i_hi = crossing(t, v, hi * MPH_MPS, False, start)
            t_lo, i_lo = crossing(t, v, lo * MPH_MPS, False, max(i_hi, 0))
            if i_hi < 0 or i_lo < 0:
                bands.setdefault((hi, lo), []).append({"seed": seed, "f_meas_n": math.nan})
                continue
            start = i_hi
            f_meas = m_eff * (hi - lo) * MPH_MPS / (t_lo - t_hi)
            sel = slice(i_hi, i_lo)
            bands.setdefault((hi, lo), []).append({
                "seed": seed, "f_meas_n": f_meas, "time_s": t_lo - t_hi,
                "speed_track_rms_rpm": float(np.sqrt(np.mean((s["w_rad_s"][sel] - s["w_v_rad_s"][sel]) ** 2)) / RPM_RAD_S),
            })
    results = []
    for (hi, lo), rr in bands.items():
        f_ref = band_mean_force(road, hi * MPH_MPS, lo * MPH_MPS)
        f_mid = road.force(0.5 * (hi + lo) * MPH_MPS)
        fm = np.array([x["f_meas_n"] for x in rr], dtype=float)
        f_meas = float(np.mean(fm))
        err_n = f_meas - f_ref
        err_pct = 100.0 * err_n / f_ref
        tol_n = max(COASTDOWN_TOL_FLOOR_N, COASTDOWN_TOL_PCT[0] / 100.0 * f_ref)
        ok = bool(np.all(np.isfinite(fm)))
        worst_pct = float(np.max(np.abs(100.0 * (fm - f_ref) / f_ref))) if ok else math.nan
        results.append({
            "band_mph": [hi, lo], "f_target_n": f_ref, "f_target_mid_n": f_mid, "f_meas_n": f_meas,
            "f_meas_runs_n": fm.tolist(), "time_s": float(np.mean([x.get("time_s", math.nan) for x in rr])),
            "error_n": err_n, "error_pct": err_pct, "max_abs_error_pct": worst_pct,
            "tolerance_n": tol_n, "goal_pct": COASTDOWN_TOL_PCT[1],
            "error_vs_mid_pct": 100.0 * (f_meas - f_mid) / f_mid,
            "pass": ok and abs(err_n) <= tol_n, "goal_met": ok and worst_pct <= COASTDOWN_TOL_PCT[1],
        })
    a, b, c = road.a, road.b, road.c
    return {
        "kind": "coastdown", "procedure": "40 CFR 1066.270 (unloaded coastdown verification)",
        "vehicle": veh.name, "effective_mass_kg": m_eff, "start_mph": v0, "bands_from_mph": top,
        "road_load_si": {"a_n": a, "b_n_per_mps": b, "c_n_per_mps2": c, "f_grade_n": road.f_grade},
        "runs": runs,
        "tolerance": {"regulation": f"+-max({COASTDOWN_TOL_FLOOR_N:g} N, {COASTDOWN_TOL_PCT[0]:g} % of F_target)",
                      "goal_pct": COASTDOWN_TOL_PCT[1],
                      "target": "band mean of A + B v + C v^2 (= dv / integral dv/F, what a coastdown measures)"},
        "results": results, "notes": notes,
        "pass": bool(results) and all(x["pass"] for x in results),
        "goal_met": bool(results) and all(x["goal_met"] for x in results),
    }


def band_mean_force(road: RoadLoad, v_hi: float, v_lo: float, n: int = 2001) -> float:
    """The force an ideal coastdown through [v_lo, v_hi] measures, M dv/dt = M (v_hi - v_lo)/T: the harmonic
    mean of F over v, (v_hi - v_lo) / integral dv / F(v)."""
    v = np.linspace(v_lo, v_hi, n)
    f = road.force_array(v)
    return float((v_hi - v_lo) / np.trapezoid(1.0 / f, v))


# --------------------------------------------------------------------------------------------------
# §1066.245 response time
# --------------------------------------------------------------------------------------------------
def response(cfg: Config, pc: PlantConfig, *, rates: Sequence[float] | None = None, v0_mph: float = 30.0,
             pre_s: float = 2.0, hold_s: float = 2.0, final_window_s: tuple[float, float] = (1.0, 1.8),
             band: float = 0.10, powertrain_time_constant_s: float = 1e-6, seed: int | None = None,
             margin: float = DEFAULT_MARGIN, recorder: Recorder | None = None,
             runner: Runner | None = None) -> dict:
    """Steps in vehicle torque from steady cruise at v0: T_road(v0) -> T_road(v0) + M_eff rate R -> T_road(v0).

    The powertrain lag is removed for the test (time constant `powertrain_time_constant_s`), so the step is a
    step at the shaft and the settling time is the dyno's. Settling: time from the step until T_dyno (true)
    stays within +-band x |step| of its final equilibrium value (mean over final_window_s after the step).
    `settling_cfr_s` is the regulation's literal reading (+-band x |final value|), looser from cruise."""
    runner = runner or OFFLINE
    if not (0.0 < final_window_s[0] < final_window_s[1] < hold_s and 0.2 < pre_s):
        raise VerifyError(f"response: the final-value window {final_window_s} s must lie inside the hold "
                          f"({hold_s:g} s) and the pre-step time ({pre_s:g} s) exceed 0.2 s")
    veh = cfg.vehicle
    r = veh.ratio_m_per_rad
    m_eff = veh.effective_mass_kg
    road = RoadLoad.from_config(veh)
    env = envelope(cfg, max(v0_mph - 5, 1.0), v0_mph + 5, margin)
    slew_max = slew_limited_rate(cfg, v0_mph, RESPONSE_TOL_S[0], band, env["max_accel_mph_s"])
    if rates is None:
        # §1066.245 (c): two rates covering the range used in testing, e.g. 0.5 and 8 mph/s. The top of this
        # rig's range is where the swashplate slew alone would use SLEW_SHARE of the 100 ms (the envelope's
        # steady-state limit is higher: the rig can hold more than it can step to within 100 ms)
        hi = slew_limited_rate(cfg, v0_mph, SLEW_SHARE * RESPONSE_TOL_S[0], band, env["max_accel_mph_s"])
        rates = sorted({0.5, hi}) if hi >= 0.5 else ([hi] if hi > 0 else [])
    if not rates:
        raise VerifyError(f"response: the dyno cannot hold 0.5 mph/s at {v0_mph:g} mph for {veh.name}")
    dt = cfg.loop.dt_s
    seed = pc.seed if seed is None else seed
    j_veh, j_sh = veh.j_veh_kgm2, cfg.rig.j_shaft_kgm2
    t_base = road.force(v0_mph * MPH_MPS) * r
    results = []
    for rate in rates:
        d_t = m_eff * rate * MPH_MPS * r
        t_on, t_off = pre_s, pre_s + hold_s
        duration = pre_s + 2 * hold_s

        profile = Profile("step", t_base, step=d_t, t_on=t_on, t_off=t_off)

        limit = max(pc.powertrain.torque_limit_nm, 1.25 * (t_base + d_t) + 5.0)
        p = plant_variant(pc, seed=seed, time_constant_s=powertrain_time_constant_s, torque_limit_nm=limit)
        s = runner.segment(cfg, p, v0_mph * MPH_MPS, duration, profile, "verify-response")
        if recorder:
            recorder.add(f"response {rate:g} mph/s", s,
                         {"rate_mph_s": rate, "t_veh_base_nm": t_base, "t_veh_step_nm": d_t, "seed": seed}, dt)
        floor = slew_floor(cfg, v0_mph, rate, band)
        for edge, t_nom in (("rise", t_on), ("fall", t_off)):
            results.append(_settling(cfg, s, road, t_nom, d_t, band, final_window_s) | {
                "rate_mph_s": rate, "edge": edge, "slew_floor_s": floor[f"{edge}_s"]})
    notes = []
    for x in results:
        x.update({"tolerance_s": RESPONSE_TOL_S[0], "goal_s": RESPONSE_TOL_S[1],
                  "pass": x["settling_s"] < RESPONSE_TOL_S[0], "goal_met": x["settling_s"] < RESPONSE_TOL_S[1]})
        for lim, what in ((RESPONSE_TOL_S[0], "the regulation's"), (RESPONSE_TOL_S[1], "our goal's")):
            if x["slew_floor_s"] >= lim:
                notes.append(f"{x['rate_mph_s']:g} mph/s {x['edge']}: the swashplate slew alone takes "
                             f"{x['slew_floor_s'] * 1e3:.0f} ms (1/a = {1 / actuator_params(cfg)[1]:.3g} s at |U| = 1): "
                             f"no controller meets {what} {lim * 1e3:.0f} ms at this step on this rig")
                break
    return {
        "kind": "response", "procedure": "40 CFR 1066.245 (response time verification)",
        "vehicle": veh.name, "j_veh_kgm2": j_veh, "j_shaft_over_j_veh": j_sh / j_veh, "speed_mph": v0_mph,
        "t_veh_base_nm": t_base, "envelope": env, "powertrain_time_constant_s": powertrain_time_constant_s,
        "slew_limited_max_rate_mph_s": slew_max,
        "tolerance": {"regulation_s": RESPONSE_TOL_S[0], "goal_s": RESPONSE_TOL_S[1],
                      "criterion": f"T_dyno (true) stays within +-{band:.0%} of the step around its final value",
                      "slew_floor": "the time the swashplate needs at full command (physics, not the controller)"},
        "results": results, "notes": notes,
        "pass": bool(results) and all(x["pass"] for x in results),
        "goal_met": bool(results) and all(x["goal_met"] for x in results),
    }


def _settling(cfg: Config, s: dict[str, np.ndarray], road: RoadLoad, t_nom: float, d_t: float, band: float,
              final_window_s: tuple[float, float]) -> dict:
    veh = cfg.vehicle
    j_veh, j_sh = veh.j_veh_kgm2, cfg.rig.j_shaft_kgm2
    t = s["t_s"]
    tv, td, w = s["t_veh_true_nm"], s["t_dyno_true_nm"], s["w_true_rad_s"]
    # the step at the shaft: the first sample whose applied vehicle torque moved by half the step
    k0 = int(np.searchsorted(t, t_nom - 0.05))
    moved = np.nonzero(np.abs(tv[k0:] - tv[k0]) > 0.5 * abs(d_t))[0]
    k_edge = k0 + int(moved[0])
    t_edge = float(t[k_edge])
    pre = (t >= t_edge - 0.2) & (t < t_edge - 0.005)
    fin = (t >= t_edge + final_window_s[0]) & (t < t_edge + final_window_s[1])
    initial, final = float(np.mean(td[pre])), float(np.mean(td[fin]))
    step = final - initial
    idx = np.nonzero((t >= t_edge) & (t < t_edge + final_window_s[1]))[0]
    dev = np.abs(td[idx] - final)

    def settle(tol: float) -> float:
        out = np.nonzero(dev > tol)[0]
        return float(t[idx[out[-1]] + 1] - t_edge) if len(out) else 0.0

    frac = (td[idx] - initial) / step if step else np.zeros(len(idx))
    i10, i90 = np.nonzero(frac >= 0.1)[0], np.nonzero(frac >= 0.9)[0]
    # the ideal dyno torque for the same T_veh and speed: J_shaft dw/dt = T_veh + T_dyno with the vehicle's dw/dt
    drag = np.array([road.torque(x) for x in w[fin]])
    ideal = -(1.0 - j_sh / j_veh) * tv[fin] - (j_sh / j_veh) * drag
    ss_err = final - float(np.mean(ideal))
    return {
        "t_veh_step_nm": float(tv[k_edge] - tv[k0]), "t_step_s": t_edge,
        "t_dyno_initial_nm": initial, "t_dyno_final_nm": final, "t_dyno_step_nm": step, "band_nm": band * abs(step),
        "settling_s": settle(band * abs(step)), "settling_cfr_s": settle(band * abs(final)),
        "rise_10_90_s": float(t[idx[i90[0]]] - t[idx[i10[0]]]) if len(i10) and len(i90) else math.nan,
        "overshoot_pct": float(100.0 * np.max((td[idx] - final) * np.sign(step)) / abs(step)) if step else math.nan,
        "steady_state_error_nm": ss_err, "steady_state_error_pct_of_step": 100.0 * ss_err / abs(step) if step else math.nan,
        "speed_err_max_rpm": float(np.max(np.abs(w[idx] - s["w_v_rad_s"][idx])) / RPM_RAD_S),
        "u_saturated_s": float(np.sum((s["flags"][idx].astype(np.int64) & SATURATED) != 0) * cfg.loop.dt_s),
    }


KINDS = {"inertia": inertia, "coastdown": coastdown, "response": response}
