"""Show the feedback design computed from the config: C(s), its discrete coefficients, the closed-loop
check C·M/(1+C·M) against T0, gain and phase margins, and the discrete closed-loop poles.
Exits 2 with a clear message when the discrete closed loop is not stable."""

from __future__ import annotations

import sys

from vvdyno_rt.control.design import noise_gains, tf_str
from vvdyno_rt.control.from_config import actuator as actuator_params
from vvdyno_rt.control.from_config import design as design_of
from vvdyno_rt.control.from_config import observer as observer_params
from vvdyno_rt.control.kalman import build_observer
from vvdyno_rt.cli.common import add_config_options, load_controller, print_json

HELP = "show the synthesized feedback (continuous and discrete), margins and closed-loop poles"


def add_arguments(p) -> None:
    add_config_options(p)
    p.add_argument("--json", action="store_true", help="print one JSON object")


def run(args) -> int:
    cfg = load_controller(args)
    des = design_of(cfg)
    k, a, b = actuator_params(cfg)
    out = des.summary()
    out["loop_rate_hz"] = cfg.loop.rate_hz
    out["feedforward"] = {"k_nm_per_u": k, "a_rad_s": a, "b_nms_per_rad": b, **cfg.controller.feedforward.model_dump(mode="json")}
    out["observer"] = cfg.controller.observer.model_dump(mode="json")
    out["vehicle"] = {"j_veh_kgm2": cfg.vehicle.j_veh_kgm2, "j_shaft_kgm2": cfg.rig.j_shaft_kgm2,
                      "j_shaft_over_j_veh": cfg.rig.j_shaft_kgm2 / cfg.vehicle.j_veh_kgm2}
    obs = build_observer(observer_params(cfg))
    out["noise_gain"] = noise_gains(cfg, des, obs)
    out["sensors"] = cfg.controller.sensors.model_dump(mode="json")
    out["resonance_guard"] = cfg.controller.resonance_guard.model_dump(mode="json")
    if cfg.controller.observer.kind == "kalman":
        out["observer"]["poles_rad_s"] = {"t_hat": obs.fast.design.poles_rad_s(), "t_ff": obs.slow.design.poles_rad_s()}
    disc = des.checks["discrete"]
    if args.json:
        print_json(out)
    else:
        ck = des.checks
        print(f"structure      {des.structure}   loop {cfg.loop.rate_hz:g} Hz")
        print(f"model M(s)     {tf_str(des.model)}")
        if des.structure == "paper":
            print(f"inner loop     Kp = {des.kp_inner:g} around P(s) = {tf_str(des.plant_ol)}")
        sp = cfg.controller.feedback.slow_pole_rad_s
        how = (f"pole placement: actuator pole cancelled, slow pole at {sp:g} rad/s" if sp is not None
               else "Youla: C cancels both model poles")
        print(f"target T(s)    {tf_str(des.target)}   ({how})")
        print(f"C(s)           {out['C']['text']}")
        if des.gain != des.gain_synthesized:
            print(f"               gain {des.gain:g} overrides the synthesized {des.gain_synthesized:.6g} (T0 then not met)")
        print(f"PID form       g={des.gain:.6g} ki={des.ki:.6g} kf={des.kf:.6g} filter pole {des.pole_c:g} rad/s")
        print(f"C(z) Tustin    num={['%.9g' % x for x in des.c_discrete.num]} den={['%.9g' % x for x in des.c_discrete.den]} (pre-warp {des.prewarp:g} rad/s)")
        if out["boost"]:
            bo = out["boost"]
            print(f"band boost     on the speed error: {bo['text']}  (x{1 + bo['gain']:g} at {bo['hz']:g} Hz, Q {bo['q']:g};"
                  " in the margins below)")
        print(f"C·M/(1+C·M) vs T0: max rel. error {ck['closed_loop_vs_T0_max_rel_err']:.3g}")
        print(f"C(z) vs C(s) below 100 rad/s: max rel. error {ck['c_discrete_vs_continuous_max_rel_err_below_100_rad_s']:.3g}")
        for name in ("continuous", "discrete"):
            m = ck[name]
            gm = "inf" if m["gain_margin_db"] is None else f"{m['gain_margin_db']:.1f} dB"
            pm = "n/a" if m["phase_margin_deg"] is None else f"{m['phase_margin_deg']:.1f} deg"
            wc = "n/a" if m["crossover_rad_s"] is None else f"{m['crossover_rad_s']:.3g} rad/s"
            print(f"margins ({name:10s}) GM {gm}, PM {pm}, crossover {wc}")
        print(f"discrete closed-loop poles (|z| max {disc['max_pole_radius']:.6f}, delay {disc['delay_samples']} sample):")
        for re_, im in disc["closed_loop_poles"]:
            print(f"   {re_:+.6f} {im:+.6f}j")
        ng = out["noise_gain"]
        sn = cfg.controller.sensors
        print(f"noise gain     sensors ({sn.torque_noise_std_nm:g} N·m cell noise, {sn.torque_resolution_nm:g} N·m / "
              f"{sn.speed_resolution_rpm:g} rpm resolution) -> dyno torque {ng['band_hz'][0]:g}-{ng['band_hz'][1]:g} Hz: "
              f"{ng['dyno_torque_noise_nm']:.3g} N·m std (cell {ng['torque_cell_to_dyno_torque_nm']:.3g}, encoder "
              f"{ng['encoder_to_dyno_torque_nm']:.3g}); x J_veh/J_shaft = {ng['vehicle_side_equivalent_nm']:.3g} N·m at the vehicle")
        if sn.speed_estimator == "interval":
            print(f"speed          interval estimator (sensors.speed_estimator; control/interval_speed.py): nonlinear. The margins "
                  f"above are its linear surrogate's (the raw reading, no low-pass; exact where its model is); the encoder "
                  f"figure above is the raw reading's, an upper bound (the estimate keeps most steps off: measure it with "
                  f"bench/bench_interval_speed.py). Interval +-{sn.speed_resolution_rpm / 2:g} rpm"
                  f"{f' + {sn.interval_margin_sigma:g} x {sn.speed_noise_std_rpm:g} rpm' if sn.speed_noise_std_rpm else ''}, pull "
                  f"{sn.interval_pull_rad_s:g} rad/s, bias gain {sn.interval_bias_gain:g}")
        if "poles_rad_s" in out["observer"]:
            pr = out["observer"]["poles_rad_s"]
            print(f"observer       Kalman: virtual vehicle |s| {', '.join(f'{x:.4g}' for x in pr['t_hat'])} rad/s; "
                  f"feedforward {', '.join(f'{x:.4g}' for x in pr['t_ff'])} rad/s")
        print(f"feedforward    K {k:.4g} N·m/U, a {a:.4g} rad/s, b {b:.4g} N·m·s/rad, lambda {cfg.controller.feedforward.lambda_rad_s:g} rad/s")
        if cfg.controller.feedforward.k_source == "rig":
            print("               (controller.feedforward.k_source: rig -- the rig's physics, K = eta dP D_max / 2 pi)")
        else:  # why K here is not docs/measurements.md's / verify's 116.8 on the paper rig
            print(f"               (k_source: model -- from the feedback model, K = k J_shaft / a = {cfg.controller.feedback.model.k:g}"
                  f" x {cfg.rig.j_shaft_kgm2:g} / {a:.4g}; the rig's physics gives K = eta dP D_max / 2 pi = "
                  f"{cfg.rig.k_nm_per_u:.4g} N·m/U, which verify and the emulator use; k_source: rig takes that one)")
        g = cfg.controller.resonance_guard
        if g.enabled:
            lam = f"lambda {g.lambda_rad_s:g} rad/s" if g.lambda_rad_s is not None else "lambda unchanged"
            print(f"resonance      guard on: {g.lobes} half-cycles in a row in {g.band_hz[0]:g}-{g.band_hz[1]:g} Hz, each "
                  f">= {g.amplitude_nm:g} N·m and >= {g.growth_min:g}x the one before -> the feedforward falls back to "
                  f"eq. 14 at {g.pole_rad_s:g} rad/s, {lam} (the feedback and its margins above are unchanged)")
    if not disc["stable"]:
        print(f"vvdyno-rt design: the discrete closed loop is unstable (max |z| = {disc['max_pole_radius']:.6f} >= 1); "
              "lower controller.feedback.omega_n_rad_s or raise loop.rate_hz", file=sys.stderr)
        return 2
    return 0
