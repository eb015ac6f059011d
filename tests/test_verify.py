"""Vehicle presets and the verification procedures (§1066.265 inertia, §1066.270 coastdown, §1066.245 response).

Short windows and single runs keep this fast; the CLI defaults run the full procedures."""

import json
import math
from pathlib import Path

import numpy as np
import pytest

from vvdyno_rt.procedures import runner, verify
from vvdyno_rt.cli import main
from vvdyno_rt.config import Config, PlantConfig, load_config, si_to_lbf
from vvdyno_rt.control.vehicle import RoadLoad
from vvdyno_rt.telemetry.rundb import read_meta, read_samples

ROOT = Path(__file__).resolve().parents[1]
PICKUP = ROOT / "config/vehicles/pickup.yaml"
CAR = ROOT / "config/vehicles/default-car.yaml"
RIG = ROOT / "config/paper-rig.yaml"


# --------------------------------------------------------------------------------------------------
# presets
# --------------------------------------------------------------------------------------------------
def test_pickup_preset_lbf_to_si_matches_hand_values():
    veh = load_config([PICKUP]).vehicle
    a, b, c = veh.road_load.si()
    # by hand: 1 lbf = 4.4482216152605 N, 1 mph = 0.44704 m/s
    assert a == pytest.approx(45.0 * 4.4482216152605, rel=1e-12)  # 200.170 N
    assert a == pytest.approx(200.16997, abs=1e-5)
    assert b == pytest.approx(0.5 * 4.4482216152605 / 0.44704, rel=1e-12)  # 4.97519 N/(m/s)
    assert b == pytest.approx(4.975194, abs=1e-6)
    assert c == pytest.approx(0.035 * 4.4482216152605 / 0.44704**2, rel=1e-12)  # 0.779043 N/(m/s)^2
    assert c == pytest.approx(0.779043, abs=1e-6)
    assert si_to_lbf(a, b, c) == pytest.approx((45.0, 0.5, 0.035), rel=1e-12)
    # the road load at 50 mph in lbf: 45 + 0.5*50 + 0.035*2500 = 157.5 lbf
    assert RoadLoad.from_config(veh).force(50 * 0.44704) / 4.4482216152605 == pytest.approx(157.5, rel=1e-9)
    assert veh.mass_kg == 2600 and veh.wheel_radius_m == 0.39
    assert veh.j_veh_kgm2 == pytest.approx(2600 * (0.39 / veh.final_drive_ratio) ** 2)


def test_default_car_preset_is_the_embedded_default():
    assert load_config([RIG, CAR]) == Config()
    assert load_config([CAR]).vehicle == Config().vehicle


def test_pickup_layers_on_the_paper_rig():
    cfg = load_config([RIG, PICKUP])
    assert cfg.vehicle == load_config([PICKUP]).vehicle


def test_envelope_pickup_at_its_real_axle_is_beyond_the_rig_and_the_preset_is_not():
    real = load_config([PICKUP], ["vehicle.final_drive_ratio=3.73"])
    env = verify.envelope(real)
    assert env["max_accel_mph_s"] < 1.0  # 1 mph/s at 40 mph needs ~1.4 U of the paper rig
    assert verify.rates_up_to(env["max_accel_mph_s"]) == [0.25]
    preset = verify.envelope(load_config([PICKUP]))
    assert preset["max_accel_mph_s"] >= 1.0 and preset["max_decel_mph_s"] >= 1.0
    assert preset["overspeed_mph"] > 85.0  # the coastdown from 80 mph (+5 mph run-in) fits under overspeed
    car = verify.envelope(Config())
    assert verify.rates_up_to(car["max_accel_mph_s"]) == [1.0]
    assert verify.rates_up_to(car["max_decel_mph_s"]) == [1.0, 2.0]
    assert verify.rates_up_to(0.1) == []


# --------------------------------------------------------------------------------------------------
# procedures
# --------------------------------------------------------------------------------------------------
def test_inertia_short_window_within_goal_both_directions():
    res = verify.inertia(Config(), PlantConfig(), rates=[1.0], runs=1, v_lo_mph=10, v_hi_mph=20)
    assert [(x["direction"], x["rate_mph_s"]) for x in res["results"]] == [("accel", 1.0), ("decel", 1.0)]
    for x in res["results"]:
        run = x["runs"][0]
        assert run["a_target_mph_s"] == pytest.approx(1.0 if x["direction"] == "accel" else -1.0, rel=0.05)
        assert abs(run["error_pct"]) < verify.INERTIA_TOL_PCT[1]
        assert x["pass"] and x["goal_met"]
        assert run["window_s"] == pytest.approx(10.0, rel=0.06)
    assert res["pass"] and res["tolerance"]["regulation_pct"] == 1.0 and res["tolerance"]["goal_pct"] == 0.25


def test_inertia_and_coastdown_catch_an_uncalibrated_torque_cell_offset():
    # a 2 N m offset the controller does not know makes the observer see 2 N m of phantom vehicle torque
    pc = PlantConfig()
    pc.torque_cell.offset_nm = 2.0
    res = verify.inertia(Config(), pc, rates=[1.0], decel_rates=[], runs=1, v_lo_mph=10, v_hi_mph=20)
    err = res["results"][0]["runs"][0]["error_pct"]
    # expected about +offset / (J_veh dw/dt) = 2 / (8.44 * 5.96) = +4 %
    assert 2.5 < err < 5.5
    assert not res["pass"]
    cd = verify.coastdown(Config(), pc, v_top_mph=20.0, v_end_mph=10.0)
    (band,) = cd["results"]
    # the phantom torque pushes: the measured road force is lower by ~2 N m / ratio = 27 N
    assert band["error_n"] == pytest.approx(-2.0 / Config().vehicle.ratio_m_per_rad, rel=0.15)
    assert not cd["pass"]


def test_coastdown_bands_and_band_mean_target():
    cfg = Config()
    res = verify.coastdown(cfg, PlantConfig(), v_top_mph=30.0, v_end_mph=10.0)
    assert [x["band_mph"] for x in res["results"]] == [[30.0, 20.0], [20.0, 10.0]]
    road = RoadLoad.from_config(cfg.vehicle)
    for x in res["results"]:
        hi, lo = (v * 0.44704 for v in x["band_mph"])
        # the band mean is between F(lo) and F(hi) and the harmonic mean over v
        assert road.force(lo) < x["f_target_n"] < road.force(hi)
        v = np.linspace(lo, hi, 20001)
        harmonic = (hi - lo) / np.trapezoid(1.0 / np.array([road.force(u) for u in v]), v)
        assert x["f_target_n"] == pytest.approx(harmonic, rel=1e-6)
        assert abs(x["error_pct"]) < 1.0 and x["pass"] and x["goal_met"]
        assert x["tolerance_n"] == pytest.approx(max(9.0, 0.01 * x["f_target_n"]))
    assert res["pass"]


def test_coastdown_start_limited_by_overspeed():
    cfg = load_config([], ["supervisor.overspeed_rpm=3000"])  # 3000 rpm = 52.7 mph for the default car
    res = verify.coastdown(cfg, PlantConfig(), v_top_mph=80.0, v_end_mph=20.0)
    assert res["bands_from_mph"] == 40.0 and res["start_mph"] == 45.0
    assert res["start_mph"] * 0.44704 / cfg.vehicle.ratio_m_per_rad * 60 / (2 * math.pi) < 0.95 * 3000
    assert any("overspeed" in n for n in res["notes"])


def test_settling_measurement_on_a_first_order_step():
    dt, tau = 0.001, 0.02
    t = np.arange(0.0, 3.0, dt)
    on = t >= 1.0
    tv = np.where(on, 10.0, 0.0)
    # a dyno torque that follows -T_veh with a first-order lag tau: settles into +-10 % after tau ln 10
    td = np.where(on, -10.0 * (1.0 - np.exp(-(t - 1.0) / tau)), 0.0)
    s = {"t_s": t, "t_veh_true_nm": tv, "t_dyno_true_nm": td, "w_true_rad_s": np.full_like(t, 1e-6),
         "w_v_rad_s": np.full_like(t, 1e-6), "flags": np.zeros_like(t)}
    cfg = load_config([], ["vehicle.road_load={kind: physical, crr: 0, cd_a_m2: 0}"])
    x = verify._settling(cfg, s, RoadLoad.from_config(cfg.vehicle), 1.0, 10.0, 0.10, (1.0, 1.8))
    assert x["t_dyno_step_nm"] == pytest.approx(-10.0, abs=1e-6)
    assert x["settling_s"] == pytest.approx(tau * math.log(10), abs=dt)
    assert x["rise_10_90_s"] == pytest.approx(tau * math.log(9), abs=dt)
    # ideal T_dyno = -(1 - J_shaft/J_veh) T_veh: the steady-state error is J_shaft/J_veh of the step
    j = cfg.rig.j_shaft_kgm2 / cfg.vehicle.j_veh_kgm2
    assert x["steady_state_error_nm"] == pytest.approx(-10.0 * j, rel=1e-3)


def test_response_small_step_settles_and_reports_both_edges():
    res = verify.response(Config(), PlantConfig(), rates=[0.2], pre_s=1.5, hold_s=1.0, final_window_s=(0.5, 0.9))
    assert [x["edge"] for x in res["results"]] == ["rise", "fall"]
    for x in res["results"]:
        assert x["t_dyno_step_nm"] == pytest.approx(-x["t_veh_step_nm"] * (1 - res["j_shaft_over_j_veh"]), rel=0.05)
        assert 0.0 < x["settling_s"] < 0.9
        assert abs(x["steady_state_error_pct_of_step"]) < 2.0
        assert x["pass"] == (x["settling_s"] < 0.1)


@pytest.mark.parametrize("vehicle", ["car", "pickup"])
def test_response_passes_at_the_default_rates_near_the_rigs_slew_floor(vehicle):
    """§1066.245 at the default rates (0.5 mph/s and the top of the range the swashplate can step within
    100 ms): every edge settles in < 100 ms, and no faster than the physical floor allows."""
    cfg = load_config([RIG, PICKUP] if vehicle == "pickup" else [])
    res = verify.response(cfg, PlantConfig())
    rates = sorted({x["rate_mph_s"] for x in res["results"]})
    assert rates[0] == 0.5 and len(rates) == 2
    hi = rates[1]
    assert verify.slew_floor(cfg, 30.0, hi)["rise_s"] <= verify.SLEW_SHARE * 0.1 < verify.slew_floor(cfg, 30.0, hi + 0.1)["rise_s"]
    assert res["pass"], res["results"]
    for x in res["results"]:
        assert 0.8 * x["slew_floor_s"] <= x["settling_s"] < 0.1, x
        assert abs(x["steady_state_error_pct_of_step"]) < 3.0, x
    if vehicle == "car":  # our goal (< 50 ms) at 0.5 mph/s; above it the floor itself is near 50 ms
        assert all(x["goal_met"] for x in res["results"] if x["rate_mph_s"] == 0.5)


def test_response_beyond_the_slew_limit_fails_and_says_it_is_the_rig():
    cfg = Config()
    res = verify.response(cfg, PlantConfig(), rates=[1.5], pre_s=1.0)
    assert not res["pass"]
    rise = next(x for x in res["results"] if x["edge"] == "rise")
    assert rise["slew_floor_s"] > 0.1 and rise["settling_s"] > 0.1
    assert any("1.5 mph/s rise" in n and "no controller meets the regulation's 100 ms" in n for n in res["notes"])
    assert 1.0 <= res["slew_limited_max_rate_mph_s"] < 1.5


def test_saturation_recovery_keeps_the_torque_in_the_band_and_the_model_inversion_steps_fastest():
    """0.5 mph/s on the car: with the saturation recovery the dyno torque does not overshoot the +-10 % band
    (the speed error is handed back with <= 1 N*m); without it the feedback removes the speed error at once
    and the torque overshoots; with eq. 16's linear inversion instead of the model the step is slower."""
    def edge(sets):
        r = verify.response(load_config(sets=sets), PlantConfig(), rates=[0.5], pre_s=1.0)
        return {x["edge"]: x for x in r["results"]}

    on = edge([])
    off = edge(["controller.feedback.recovery_tau_s=0"])
    tustin = edge(["controller.feedforward.inversion=tustin"])
    for e in ("rise", "fall"):
        assert on[e]["overshoot_pct"] < 10.0 < off[e]["overshoot_pct"], (on[e], off[e])
        assert on[e]["settling_s"] < 0.05 and off[e]["settling_s"] > 0.05
        assert tustin[e]["u_saturated_s"] < on[e]["u_saturated_s"]
    assert tustin["rise"]["settling_s"] > on["rise"]["settling_s"]


# --------------------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------------------
def test_cli_verify_coastdown_json_and_run_database(tmp_path, capsys):
    db = tmp_path / "cd.sqlite"
    rc = main(["verify", "coastdown", "--speed", "20", "--db", str(db), "--json"])
    out = capsys.readouterr().out.strip().splitlines()
    assert rc == 0 and len(out) == 1
    res = json.loads(out[0])
    assert res["kind"] == "coastdown" and res["pass"] and res["db"] == str(db)
    meta = read_meta(db)
    assert meta["mode"] == "verify-coastdown" and meta["outcome"] == "pass"
    assert json.loads(meta["verify_json"])["results"] == res["results"]
    seg = json.loads(meta["segments_json"])
    s = read_samples(db)
    assert len(s["t_s"]) == seg[-1]["tick1"] and np.all(np.diff(s["tick"]) == 1)


def test_cli_verify_text_shows_tolerances_and_exit_1_on_fail(tmp_path, capsys):
    rc = main(["verify", "coastdown", "--speed", "20", "--no-db", "--set", "plant.torque_cell.offset_nm=2"])
    out = capsys.readouterr().out
    assert rc == 1
    assert "tolerance +-9.0 N, goal +-1 %" in out and "FAIL" in out and "result: FAIL" in out


def test_cli_verify_bad_input_exit_2(capsys):
    assert main(["verify", "inertia", "--channel", "vcan0"]) == 2
    assert "--channel needs --interface" in capsys.readouterr().err
    assert main(["verify", "inertia", "--interface", "socketcan"]) == 2
    assert "needs --channel" in capsys.readouterr().err
    assert main(["verify", "inertia", "--rates", "1,x", "--no-db"]) == 2
    assert main(["verify", "response", "--rates", "-1", "--no-db"]) == 2
    with pytest.raises(runner.VerifyError, match="final-value window"):
        verify.response(Config(), PlantConfig(), rates=[0.5], hold_s=1.5)
    assert main(["verify", "coastdown", "--set", "vehicle.mass_kg=-5", "--no-db"]) == 2
    with pytest.raises(SystemExit) as e:
        main(["verify", "bogus"])
    assert e.value.code == 2


# --------------------------------------------------------------------------------------------------
# over the bus: the daemon and the emulator as processes
# --------------------------------------------------------------------------------------------------
def test_profile_json_round_trip_and_bad_profile_exit_2(capsys):
    p = runner.Profile("step", 16.7, step=25.0, t_on=2.0, t_off=4.0)
    assert runner.Profile.from_json(p.to_json()) == p
    assert p(1.999) == 16.7 and p(2.0) == pytest.approx(41.7) and p(4.0) == 16.7
    r = runner.Profile("ramp", 10.0, ramp_s=1.0)
    assert r(0.0) == 0.0 and r(0.5) == pytest.approx(5.0) and r(2.0) == 10.0
    assert main(["emulate", "--interface", "virtual", "--channel", "x", "--profile", '{"kind": "spline"}']) == 2
    assert "kind const, ramp, step or table" in capsys.readouterr().err


@pytest.mark.twoproc
def test_verify_response_over_the_bus_matches_offline(tmp_path, capsys):
    """One §1066.245 step (0.5 mph/s) through `vvdyno-rt run` and `vvdyno-rt emulate` on the loopback hub, in
    real time: the step lands where the profile puts it (time 0 = the daemon taking over), the dyno torque
    steps by what the offline run gives, and it settles in the offline run's regime. Measured on a quiet
    machine: 39 / 29 ms as offline; a hiccup of this VM or the hub during a step reached 79 and 113 ms, so the
    bound only separates a working path from a broken one and the verdict is not asserted (exit code and
    verdict must agree)."""
    db = tmp_path / "resp.sqlite"
    # (a 50-100 ms stall of this VM would fault the segment -- OVERRUN -- and fail the procedure: see twoproc.py)
    rc = main(["verify", "response", "--interface", "remote", "--rates", "0.5", "--db", str(db), "--json",
               "--set", "supervisor.max_stall_periods=200"])
    cap = capsys.readouterr()
    out = cap.out.strip().splitlines()
    assert out, (rc, cap.err[-2000:])
    res = json.loads(out[-1])
    assert res["runner"] == "bus" and res["bus"].startswith("remote:")
    seg = res["bus_segments"][0]
    assert seg["faults_during_segment"] == [], seg  # (it faults on a stale cell once the emulator has stopped)
    assert seg["emulator"]["held_publishes"] > 0 and seg["emulator"]["timeout_steps"] < 20, seg
    offline = {x["edge"]: x for x in verify.response(Config(), PlantConfig(), rates=[0.5])["results"]}
    for x in res["results"]:
        assert x["t_step_s"] == pytest.approx(2.0 if x["edge"] == "rise" else 4.0, abs=0.01), x
        assert x["t_dyno_step_nm"] == pytest.approx(offline[x["edge"]]["t_dyno_step_nm"], rel=0.05), x
        # a broken path (no control, misaligned time) settles in >= 1 s or never; a hiccup of this VM or the
        # hub during the step costs up to ~0.1 s (measured 113 ms once, against 29 offline)
        assert x["settling_s"] < 0.3, x
        print(f"over the bus {x['edge']}: settling {x['settling_s'] * 1e3:.0f} ms (offline "
              f"{offline[x['edge']]['settling_s'] * 1e3:.0f} ms)")
    assert rc == (0 if res["pass"] else 1)
    s = read_samples(db)
    assert len(s["t_s"]) > 5000 and np.all(np.isfinite(s["t_dyno_true_nm"]))


def test_a_large_speed_error_after_saturation_is_handed_back_within_recovery_max_tau():
    """A 1.6 mph/s step (beyond what the swashplate can follow) leaves the shaft ~240 rpm ahead of w_v: with
    only the 1 N*m limit it would take ~10 s to hand back; recovery_max_tau_s (1 s) bounds that."""
    def errors(sets):
        cap = {}

        class Rec:
            def add(self, label, s, detail, dt):
                cap["s"] = s

        verify.response(load_config(sets=sets), PlantConfig(), rates=[1.6], recorder=Rec())
        s = cap["s"]
        t, e = s["t_s"], np.abs(s["w_rad_s"] - s["w_v_rad_s"])
        peak = float(np.max(e[(t > 2.0) & (t < 4.0)]))
        return peak, float(np.max(e[(t > 3.9) & (t < 4.0)])) / peak

    peak, left = errors([])
    peak_slow, left_slow = errors(["controller.feedback.recovery_max_tau_s=1000"])
    assert peak > 20.0 and peak == pytest.approx(peak_slow, rel=0.05)  # rad/s: the saturation itself is the same
    assert left < 0.25 < 0.6 < left_slow, (left, left_slow)
