"""identify (docs/procedures.md#identify) and check's model-vs-rig warning (docs/procedures.md#identify).

The identification runs the excitation through the supervised tick on plant variants whose parameters are not the
paper's (the controller config, i.e. the fit's starting point, stays the paper rig's), and must find the plant's
truth; the identifiability limit (T_veh = 0 alone gives K/J, not K and J) is shown, not only stated."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from vvdyno_rt.procedures import identify as ident
from vvdyno_rt.cli import main
from vvdyno_rt.config import ConfigError, load_config, load_plant
from vvdyno_rt.units import RPM_RAD_S

ROOT = Path(__file__).resolve().parents[1]
RIG = str(ROOT / "config/paper-rig.yaml")
PLANT = str(ROOT / "config/plant/paper-rig.yaml")

# three rigs in the suite (each identification is ~20 s of CPU): every parameter moves in at least one, in both
# directions; bench/bench_identify.py runs more (one parameter at a time) and prints the table
VARIANTS = {
    "displacement_efficiency": ["actuator.displacement_max_cc_per_rev=85", "actuator.efficiency_pumping=0.9",
                                "actuator.efficiency_motoring=0.72"],
    # a small, slow rig (too weak for the UDDS with the default car: it saturates; identification only)
    "small_slow": ["shaft.j_dyno_kgm2=0.15", "actuator.displacement_max_cc_per_rev=50",
                   "actuator.swash_time_constant_s=0.3", "shaft.damping_nms_per_rad=0.02", "shaft.j_trans_kgm2=0.012"],
    # four parameters moved at once (= bench/bench_identify.py's "combined"; the full-UDDS comparison below)
    "combined": ["shaft.j_dyno_kgm2=0.35", "actuator.displacement_max_cc_per_rev=75",
                 "actuator.swash_time_constant_s=0.12", "shaft.damping_nms_per_rad=0.15"],
}
J_DYNO_ONLY = ["shaft.j_dyno_kgm2=0.55"]  # one parameter moved: the passive-only and cell-sign cases
REQUIRED = ("k_pump_nm_per_u", "k_motor_nm_per_u", "a_rad_s", "damping_nms_per_rad", "j_dyno_kgm2")


def _cfg(*sets):
    return load_config([RIG], list(sets))


@pytest.fixture(scope="module")
def results():
    cfg = _cfg()
    out = {}
    for name, sets in VARIANTS.items():
        pc = load_plant([PLANT], sets)
        out[name] = (ident.identify(cfg, pc), ident.plant_truth(pc, cfg), pc)
    return out


@pytest.mark.parametrize("name", sorted(VARIANTS))
def test_identifies_the_plant_within_3_percent(results, name):
    res, truth, pc = results[name]
    cfg = _cfg()
    assert not res["notes"], res["notes"]
    for k in REQUIRED:
        err = res["params"][k] / truth[k] - 1
        assert abs(err) < 0.03, f"{name}: {k} {res['params'][k]:.6g} vs true {truth[k]:.6g} ({100 * err:+.2f} %)"
        ci = res["ci95"][k]
        assert math.isfinite(ci) and 0 < ci < 0.03 * truth[k], f"{name}: {k} interval {ci}"
    # the parameter this variant moved is found far from the fit's starting point (the paper rig's)
    start = {"k_pump_nm_per_u": cfg.rig.k_nm_per_u, "k_motor_nm_per_u": cfg.rig.k_nm_per_u, "a_rad_s": cfg.rig.a_rad_s,
             "damping_nms_per_rad": cfg.rig.damping_nms_per_rad, "j_dyno_kgm2": cfg.rig.j_dyno_kgm2}
    moved = [k for k in REQUIRED if abs(truth[k] / start[k] - 1) > 0.2]
    assert moved, f"{name}: a variant must move a parameter"
    for k in moved:
        assert abs(res["params"][k] / start[k] - 1) > 0.15
    # the derived controller model is eq. 10 of the identified parameters
    m, p = res["controller_model"], res["params"]
    j = p["j_dyno_kgm2"] + p["j_trans_kgm2"]
    assert m["p1"] == pytest.approx(p["a_rad_s"])
    assert m["p2"] == pytest.approx(p["damping_nms_per_rad"] / j)
    assert m["k"] == pytest.approx(p["a_rad_s"] * 0.5 * (p["k_pump_nm_per_u"] + p["k_motor_nm_per_u"]) / j)
    # the excitation stayed inside its band, far below the supervisor's overspeed
    assert res["max_speed_rpm"] < 0.6 * cfg.supervisor.overspeed_rpm


def test_quadrants_differ_as_the_efficiencies_do(results):
    res, truth, _ = results["displacement_efficiency"]
    ratio = res["params"]["k_pump_nm_per_u"] / res["params"]["k_motor_nm_per_u"]
    assert ratio == pytest.approx(0.9 / 0.72, rel=0.01)


def test_passive_alone_gives_ratios_not_k_and_j():
    """T_veh = 0: T_meas = -J_trans dw/dt, so K, b and J_dyno scale together. With the config's J_dyno wrong by
    2.26x, K and b come out wrong by about the same factor while K/J, b/J and a are right."""
    cfg = _cfg()
    pc = load_plant([PLANT], J_DYNO_ONLY)
    truth = ident.plant_truth(pc, cfg)
    p = ident.plan(cfg, vehicle_torque_nm=0.0)
    assert [s.kind for s in p.segments] == ["passive"]
    fr = ident.fit(ident.run_excitation(cfg, pc, p), cfg)
    assert "j_dyno_kgm2" in fr.fixed and any("not separable" in n for n in fr.notes)
    th = fr.params
    assert math.isnan(fr.ci95["j_dyno_kgm2"])

    def over_j(d, k):
        return d[k] / (d["j_dyno_kgm2"] + d["j_trans_kgm2"])

    for k in ("k_pump_nm_per_u", "k_motor_nm_per_u", "damping_nms_per_rad"):
        assert over_j(th, k) == pytest.approx(over_j(truth, k), rel=0.03)
        assert abs(th[k] / truth[k] - 1) > 0.3  # the absolute value is off by the inertia's error
    assert th["a_rad_s"] == pytest.approx(truth["a_rad_s"], rel=0.03)


def test_low_overspeed_limits_the_excitation():
    cfg = _cfg("supervisor.overspeed_rpm=1200")
    pc = load_plant([PLANT])
    p = ident.plan(cfg)
    assert p.w_hi < 1200 * RPM_RAD_S
    segs = ident.run_excitation(cfg, pc, p)
    assert max(s["w_max"] for s in segs) < 1200 * RPM_RAD_S


def test_supervisor_fault_aborts(tmp_path, capsys):
    cfg = _cfg()
    pc = load_plant([PLANT], ["faults.cell_silent_from_s=3"])
    with pytest.raises(ident.IdentifyError, match="STALE|faulted"):
        ident.run_excitation(cfg, pc, ident.plan(cfg, passive_s=6, vehicle_torque_nm=0))
    rc = main(["identify", "-c", RIG, "--plant", PLANT, "--set", "plant.faults.cell_silent_from_s=3",
               "--passive-s", "6", "--vehicle-torque", "0"])
    assert rc == 1
    assert "faulted" in capsys.readouterr().err


def test_excitation_is_a_controller_for_the_tick():
    cfg = _cfg()
    p = ident.plan(cfg)
    e = ident.Excitation(cfg, p, p.segments[0])
    e.reset(100.0, 0.0, 1.4e7)
    s = [e.step(100.0, 0.0, 1.4e7) for _ in range(2000)]
    u = np.array([x.u for x in s])
    assert e.last is s[-1] and e.flags == 0
    assert np.all(np.abs(u) <= 0.9 * max(-cfg.controller.limits.u_min, cfg.controller.limits.u_max))
    assert len(np.unique(np.sign(u - np.mean(u)))) == 2  # both directions: pumping and motoring
    # far above the band the guard pushes U down whatever the PRBS says
    e.reset(1e4 * RPM_RAD_S, 0.0, 1.4e7)
    assert all(e.step(p.w_hi * 1.01, 0.0, 1.4e7).u < 0 for _ in range(500))


@pytest.mark.parametrize("opt,val", [("--amplitude", "0.9"), ("--passive-s", "1"), ("--vehicle-s", "1e9"), ("--max-rpm", "nan")])
def test_bad_options_exit_2_naming_them(capsys, opt, val):
    try:
        rc = main(["identify", "-c", RIG, opt, val])
    except SystemExit as e:  # argparse's own refusal (a non-finite number)
        rc = e.code
    assert rc == 2
    assert opt in capsys.readouterr().err


def test_cli_fragment_layers_and_passes_check(tmp_path, capsys):
    frag = tmp_path / "frag.yaml"
    sets = [a for s in VARIANTS["displacement_efficiency"] for a in ("--set", f"plant.{s}")]
    rc = main(["identify", "-c", RIG, "--plant", PLANT, *sets, "--passive-s", "12", "--vehicle-s", "12",
               "--out", str(frag), "--json"])
    assert rc == 0
    res = json.loads(capsys.readouterr().out)
    doc = yaml.safe_load(frag.read_text())
    assert doc == res["fragment"]
    assert "95 %" in frag.read_text()
    cfg = load_config([RIG, str(frag)])
    truth = res["emulator_truth"]
    k_true = 0.5 * (truth["k_pump_nm_per_u"] + truth["k_motor_nm_per_u"])
    assert cfg.rig.k_nm_per_u == pytest.approx(k_true, rel=0.01)
    assert cfg.controller.feedback.model.k == pytest.approx(res["controller_model"]["k"], rel=1e-5)
    rc = main(["check", "-c", RIG, "-c", str(frag), "--no-rt-probe", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0 and not out["model_vs_rig"]["warn"]
    assert out["model_vs_rig"]["freq_response_max_rel_error"] < 1e-4
    # the paper's eq. 12 model on this rig: the identified rig.* alone, the model left at eq. 12 -> a warning
    rig_only = tmp_path / "rig_only.yaml"
    rig_only.write_text(yaml.safe_dump({"rig": doc["rig"]}))
    rc = main(["check", "-c", RIG, "-c", str(rig_only), "--no-rt-probe", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0  # non-fatal
    assert out["model_vs_rig"]["warn"]
    assert any("controller.feedback.model disagrees" in w for w in out["warnings"])


def _check(capsys, *extra):
    rc = main(["check", "-c", RIG, "--no-rt-probe", *extra])
    return rc, capsys.readouterr().out


def test_check_paper_rig_does_not_warn_other_rig_does(capsys):
    c = ident.model_vs_rig(_cfg())
    # eq. 12 vs eq. 10 on the paper rig: K 126.5 vs 116.8 (+8.3 %), loop gain k 2835 vs 2595 (+9.25 %, the largest
    # frequency-response error), b/J 0.2972 vs 0.2668 (+11.4 %, but it only moves the response below ~1 rad/s)
    assert c["params"]["K_nm_per_u"]["rel_diff"] == pytest.approx(126.5 / 116.77 - 1, abs=2e-3)
    assert c["freq_response_max_rel_error"] == pytest.approx(2835 / (5.5556 * 116.77 / 0.25) - 1, abs=2e-3)
    assert not c["warn"]
    rc, out = _check(capsys)
    assert rc == 0 and "disagrees" not in out and "model vs rig" in out
    for sets in (["rig.swash_time_constant_s=0.07"], ["rig.j_dyno_kgm2=0.55"], ["rig.damping_nms_per_rad=0.25"],
                 ["rig.efficiency=0.95"]):
        rc, out = _check(capsys, *[a for s in sets for a in ("--set", s)])
        assert rc == 0 and "WARNING: controller.feedback.model disagrees" in out, sets


def test_check_tolerance_is_the_config_key(capsys):
    rc, out = _check(capsys, "--set", "controller.feedback.model_check_fraction=0.05")
    assert rc == 0 and "WARNING: controller.feedback.model disagrees" in out and "limit 5 %" in out
    with pytest.raises(ConfigError, match="model_check_fraction"):
        _cfg("controller.feedback.model_check_fraction=0")


@pytest.mark.slow
def test_controller_from_identified_model_matches_true_on_udds(results, tmp_path):
    """The first 400 s of UDDS x 0.65 (its first hill and the stop-and-go after it) on the "combined" variant: the
    controller designed from the identified fragment within 10 % of the torque error (torque_err_true_lowpass_std_nm)
    of the one designed from the plant's true parameters; the paper's model on this rig is clearly worse (the
    comparison can tell a wrong model apart). The full cycle: bench/bench_identify.py (0.451 vs 0.452 N m)."""
    from vvdyno_rt.offline import sim

    res, truth, pc = results["combined"]
    cfg0 = _cfg()
    f_id, f_true = tmp_path / "identified.yaml", tmp_path / "true.yaml"
    f_id.write_text(yaml.safe_dump(res["fragment"]))
    f_true.write_text(yaml.safe_dump(ident.fragment(truth, cfg0)))
    err = {}
    for name, files in (("identified", [RIG, str(f_id)]), ("true", [RIG, str(f_true)]), ("paper", [RIG])):
        r = sim.run(load_config(files), pc, duration_s=400.0)
        assert r.fault == "NONE", (name, r.fault)
        err[name] = r.metrics["torque_err_true_lowpass_std_nm"]
    assert err["identified"] == pytest.approx(err["true"], rel=0.10), err
    assert err["paper"] > 1.2 * err["true"], err


def test_cell_sign_is_the_configs():
    """A cell mounted the other way round (plant torque_cell.sign -1, controller.sensors.torque_sign -1): the fit
    reads the torque through the controller's sign, as the controller does."""
    cfg = _cfg("controller.sensors.torque_sign=-1")
    pc = load_plant([PLANT], J_DYNO_ONLY + ["torque_cell.sign=-1"])
    res = ident.identify(cfg, pc, ident.plan(cfg, passive_s=12, vehicle_s=12))
    truth = ident.plant_truth(pc, cfg)
    for k in REQUIRED:
        assert res["params"][k] == pytest.approx(truth[k], rel=0.03), k


# --------------------------------------------------------------------------------------------------
# the plan and the vehicle torque as data (the daemon's --excitation, the emulator's --profile)
# --------------------------------------------------------------------------------------------------
def test_plan_json_round_trip_and_malformed_plans_name_the_field():
    cfg = _cfg()
    p = ident.plan(cfg, passive_s=10, vehicle_s=12, seed=7)
    q = ident.Plan.from_json(p.to_json())
    assert q == p
    ident.check_plan(cfg, q)
    d = json.loads(p.to_json())
    for mutate, field in ((lambda d: d.pop("segments"), "segments"),
                          (lambda d: d["segments"][0].update(kind="idle"), "kind"),
                          (lambda d: d["segments"][1].update(set_speeds_rad_s=[100.0, "x"]), "set_speeds_rad_s"),
                          (lambda d: d["segments"][0].update(seed=-1), "seed"),
                          (lambda d: d["segments"][0].update(duration_s=float("nan")), "duration_s"),
                          (lambda d: d["segments"][0].update(duration_s=1e9), "duration_s"),
                          (lambda d: d["segments"][0].update(set_speeds_rad_s=[100.0] * 101), "set_speeds_rad_s"),
                          (lambda d: d.update(amplitude_u=True), "amplitude_u"),
                          (lambda d: d.update(w_hi=None), "w_hi")):
        bad = json.loads(json.dumps(d))
        mutate(bad)
        with pytest.raises(ident.IdentifyError) as e:
            ident.Plan.from_json(json.dumps(bad))
        assert field in str(e.value), (field, str(e.value))
    with pytest.raises(ident.IdentifyError, match="is JSON"):
        ident.Plan.from_json("{not json")
    # a plan beyond this config's limits is refused before anything moves
    over = ident.Plan.from_json(p.to_json())
    over.w_hi = cfg.supervisor.overspeed_rpm * RPM_RAD_S * 1.01
    with pytest.raises(ident.IdentifyError, match="overspeed_rpm"):
        ident.check_plan(cfg, over)
    loud = ident.Plan.from_json(p.to_json())
    loud.amplitude_u = 0.9
    with pytest.raises(ident.IdentifyError, match="amplitude_u"):
        ident.check_plan(cfg, loud)


def test_vehicle_torque_profile_is_the_same_steps_through_json():
    from vvdyno_rt.procedures.runner import Profile

    prof = ident.vehicle_torque(20.0, 12.0, 3)
    back = Profile.from_json(prof.to_json())
    assert back == prof
    ts = np.linspace(-0.5, 14.0, 3001)
    vals = [back(t) for t in ts]
    assert vals == [prof(t) for t in ts]
    assert set(vals) <= {-20.0, -10.0, 10.0, 20.0} and len(set(vals)) > 1
    assert prof(-1.0) == prof.values[0]  # before the first step: the first level
    for bad in ('{"kind": "table", "times": [0, 1], "values": [1]}', '{"kind": "table", "times": [1, 0], "values": [1, 2]}',
                '{"kind": "table", "times": [0], "values": [NaN]}', '{"kind": "const", "times": [0]}',
                '{"kind": "const", "level": "5"}', '{"kind": "step", "bogus": 1}'):
        with pytest.raises(ValueError):
            Profile.from_json(bad)


def test_run_excitation_refuses_bad_plans_with_exit_2(tmp_path, capsys):
    cfg = _cfg()
    good = tmp_path / "plan.json"
    good.write_text(ident.plan(cfg, passive_s=10, vehicle_s=10).to_json())
    base = ["run", "-c", RIG, "--interface", "virtual", "--channel", "idtest", "--no-db", "--no-rt"]
    cases = [(["--excitation", str(tmp_path / "missing.json")], "missing.json"),
             (["--excitation", str(good), "--segment", "2"], "segments 0..1"),
             (["--segment", "1"], "--segment is for --excitation")]
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({**json.loads(good.read_text()), "w_hi": 1e6}))
    cases.append((["--excitation", str(bad)], "overspeed_rpm"))
    for extra, needle in cases:
        assert main(base + extra) == 2, extra
        err = capsys.readouterr().err
        assert needle in err and "Traceback" not in err, (extra, err)


# --------------------------------------------------------------------------------------------------
# what a bus does to the measurements: late frames (held samples) and a fractional latency
# --------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def short_segments():
    """(cfg, plan, each segment's samples from its first RUNNING tick, the measured segments) offline."""
    cfg = _cfg()
    pc = load_plant([PLANT], [])
    p = ident.plan(cfg, passive_s=10, vehicle_s=10)
    raw = [ident.offline_segment(cfg, pc, p, i) for i in range(len(p.segments))]
    return cfg, p, raw, [ident.measured(cfg, seg, s) for seg, s in zip(p.segments, raw)]


def test_held_cell_samples_are_left_out_of_the_fit(short_segments):
    """Over a bus a cell frame that arrives late leaves the tick on the previous sample (flagged): one sample
    staler than the rest. 15 % of the ticks so held, in runs of 1-3 ticks: through identify.measured (left out
    of the residuals, interpolated where the model takes them as inputs) the fit is the clean one's; taken as
    measurements (the flag cleared), it is not."""
    from vvdyno_rt.flags import FLAG_NO_NEW_CELL

    cfg, p, raw, segs = short_segments
    clean = ident.fit(segs, cfg, delay_samples=1)
    rng = np.random.default_rng(5)
    masked, naive = [], []
    for seg, s in zip(p.segments, raw):
        n = len(s["u"])
        held = np.zeros(n, bool)
        for i in range(50, n - 5):
            if rng.random() < 0.08:
                held[i:i + int(rng.integers(1, 4))] = True
        idx = np.arange(n)
        for j in np.nonzero(held)[0]:
            idx[j] = idx[j - 1]  # the sample repeated in a held tick
        h = dict(s, w_rad_s=s["w_rad_s"][idx], t_meas_nm=s["t_meas_nm"][idx],
                 flags=np.where(held, s["flags"].astype(np.int64) | FLAG_NO_NEW_CELL, s["flags"]))
        assert 0.1 < held[:int(round(seg.duration_s / cfg.loop.dt_s))].mean() < 0.25
        masked.append(ident.measured(cfg, seg, h))
        naive.append(ident.measured(cfg, seg, dict(h, flags=s["flags"])))
    fm = ident.fit(masked, cfg, delay_samples=1)
    fn = ident.fit(naive, cfg, delay_samples=1)
    for k in REQUIRED:
        assert fm.params[k] == pytest.approx(clean.params[k], abs=2 * clean.ci95[k]), k
    best = max(abs(fm.params[k] / clean.params[k] - 1) for k in REQUIRED)
    worst = max(abs(fn.params[k] / clean.params[k] - 1) for k in REQUIRED)
    print(f"15 % held samples: worst parameter off the clean fit by {100 * best:.3f} % left out, "
          f"{100 * worst:.3f} % taken as measurements")
    assert worst > 3 * best


def test_a_later_measurement_is_found_as_a_longer_delay(short_segments):
    """The same data with the measurements one sample later: the fitted loop delay is one sample longer and the
    parameters are where they were -- with the bus's fit (quarter samples searched around the best whole one, the
    robust loss), which must not invent a fraction where there is none."""
    cfg, _, _, segs = short_segments
    base = ident.fit(segs, cfg, over_bus=True)
    late = [dict(sg, w=np.concatenate((sg["w"][:1], sg["w"][:-1])), tm=np.concatenate((sg["tm"][:1], sg["tm"][:-1])))
            for sg in segs]
    shifted = ident.fit(late, cfg, over_bus=True)
    assert shifted.delay_samples == base.delay_samples + 1
    for k in REQUIRED:
        assert shifted.params[k] == pytest.approx(base.params[k], rel=0.002), k
    assert not base.notes and not shifted.notes, (base.notes, shifted.notes)


# --------------------------------------------------------------------------------------------------
# over the bus: the daemon (run --excitation) and the emulator as processes, in real time
# --------------------------------------------------------------------------------------------------
# a 50-100 ms stall of this VM (a loop stall, or the relay's: a 51 ms cell gap faulted STALE_SENSOR once, with two
# other simulations running) is not what these test
BUS_SETS = ["--set", "supervisor.max_stall_periods=200", "--set", "supervisor.stale_ms=200"]


def _bus_failure(err: str) -> str:
    """identify's error and, from the segment it names (kept on failure), the supervisor's events, the loop's last
    second and both processes' logs (twoproc.diagnose)."""
    import re

    from twoproc import diagnose

    m = re.search(r"logs in (\S+)", err)
    seg = Path(m.group(1).rstrip(";")) if m else None
    more = diagnose(seg, db=seg / "run.sqlite") if seg is not None and seg.is_dir() else "(no segment directory named)"
    return err[-3000:] + "\n" + more


@pytest.mark.twoproc
def test_identify_over_the_bus_agrees_with_offline(tmp_path, capsys):
    """`identify --interface remote`: each segment through `vvdyno-rt run --excitation` and `vvdyno-rt emulate` on
    the loopback hub. The daemon's own supervisor ran it (no fault, every segment tick RUNNING), the fit takes what
    the daemon measured, and it finds the plant: every required parameter within 3 % of the emulator's truth (the
    issue's accuracy) and within 1.5 % of the offline identification of the same plan. The intervals over the bus
    are wider (the relay's latency jitter: held cell samples, a delay that is not sharp) and the distance to the
    offline estimate is printed in units of the two intervals combined (the closing note has a series)."""
    frag = tmp_path / "bus.yaml"
    runs = tmp_path / "runs"
    rc = main(["identify", "-c", RIG, "--plant", PLANT, "--passive-s", "10", "--vehicle-s", "10", "--interface",
               "remote", "--json", "--out", str(frag), "--runs-dir", str(runs), *BUS_SETS])
    cap = capsys.readouterr()
    assert rc == 0, _bus_failure(cap.err)
    bus = json.loads(cap.out.strip().splitlines()[-1])
    assert bus["runner"] == "bus" and bus["bus"].startswith("remote:")
    assert len(bus["bus_segments"]) == 2
    for seg in bus["bus_segments"]:
        assert seg["faults_during_segment"] == [] and seg["identify"]["ticks"] == 10000, seg
        # a tick that woke too late sends the safe command instead (the supervisor's gap rule) and resumes: its
        # U is what was sent, and the fit takes it as such; more than a few such ticks would be a broken loop
        assert seg["identify"]["ticks_not_running"] < 100, seg
    cfg = _cfg("supervisor.max_stall_periods=200", "supervisor.stale_ms=200")
    pc = load_plant([PLANT], [])
    off = ident.identify(cfg, pc, ident.plan(cfg, passive_s=10, vehicle_s=10))
    truth = bus["emulator_truth"]
    print("bus segments:", json.dumps(bus["bus_segments"]), "notes:", bus["notes"], "delay", bus["delay_samples"],
          "residuals", bus["residuals"])
    for k in REQUIRED:
        b, o = bus["params"][k], off["params"][k]
        ratio = abs(b - o) / math.hypot(bus["ci95"][k], off["ci95"][k])
        print(f"{k}: bus {b:.6g} +- {bus['ci95'][k]:.3g}, offline {o:.6g} +- {off['ci95'][k]:.3g}, truth "
              f"{truth[k]:.6g}; |bus - offline| = {ratio:.2f} combined intervals")
        assert b == pytest.approx(truth[k], rel=0.03), k
        assert b == pytest.approx(o, rel=0.015), k
        assert bus["ci95"][k] > 0 and math.isfinite(bus["ci95"][k]), k
    assert yaml.safe_load(frag.read_text())["rig"]

    # the same recordings fitted again from the run databases alone (identify --from-runs: what a rig's recordings
    # get): the daemon's measured signals and its stored config and segment, no emulator, no truth -- the same fit
    dbs = sorted(str(p) for p in runs.glob("run-*.sqlite"))
    assert len(dbs) == 2, dbs
    timeout_ms = pc.actuator.command_timeout_ms  # the emulated drive's timeout, as the live fit took it
    rc = main(["identify", "--from-runs", *dbs, "--drive-timeout-ms", repr(timeout_ms), "--json",
               "--out", str(tmp_path / "again.yaml")])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    again = json.loads(cap.out.strip().splitlines()[-1])
    assert again["runner"] == "from-runs" and again["emulator_truth"] is None and len(again["runs"]) == 2
    for k in REQUIRED:
        assert again["params"][k] == pytest.approx(bus["params"][k], rel=1e-9), k
    assert yaml.safe_load((tmp_path / "again.yaml").read_text())["rig"] == yaml.safe_load(frag.read_text())["rig"]


def test_from_runs_refuses_what_is_not_an_excitation_recording(tmp_path, capsys):
    sim_db = tmp_path / "sim.sqlite"
    assert main(["sim", "--duration", "1", "--db", str(sim_db)]) == 0
    junk = tmp_path / "junk.sqlite"
    junk.write_bytes(b"not a database at all" * 50)
    capsys.readouterr()
    for argv, says in ((["--from-runs", str(sim_db)], "not an excitation run"),
                       (["--from-runs", str(junk)], "not a vvdyno-rt run database"),
                       (["--from-runs", str(tmp_path / "missing.sqlite")], "missing.sqlite"),
                       (["--from-runs", str(sim_db), "--interface", "remote"], "takes no --interface"),
                       (["--runs-dir", str(tmp_path / "r")], "needs --interface")):
        assert main(["identify", *argv]) == 2, argv
        err = capsys.readouterr().err
        assert says in err and "Traceback" not in err, (argv, err)
    assert not (tmp_path / "r").exists()


@pytest.mark.twoproc
def test_identify_killed_leaves_no_daemon_running(tmp_path):
    """SIGKILL the orchestrating `identify --interface remote` mid-segment: its daemon and emulator must not
    outlive it (PR_SET_PDEATHSIG): the daemon gets SIGTERM, its safe stop, and records why it stopped."""
    import os
    import signal
    import subprocess
    import sys
    import time

    from vvdyno_rt.runtime.procs import child_env
    from vvdyno_rt.telemetry.rundb import read_meta

    work = tmp_path / "work"
    proc = subprocess.Popen([sys.executable, "-m", "vvdyno_rt", "identify", "-c", RIG, "--passive-s", "30",
                             "--vehicle-s", "30", "--interface", "remote", *BUS_SETS],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=child_env(TMPDIR=str(work)))
    work.mkdir()
    try:
        deadline = time.monotonic() + 60
        db = None
        while time.monotonic() < deadline and db is None:
            time.sleep(0.2)
            hits = list(work.glob("vvdyno-verify-*/segment-001/run.sqlite"))
            samples = list(work.glob("vvdyno-verify-*/segment-001/daemon.log"))
            if hits and samples and b'"RUNNING"' in samples[0].read_bytes():
                db = hits[0]
        assert db is not None, proc.stderr.read1(4000) if proc.poll() is not None else "no segment started"
        children = subprocess.run(["pgrep", "-P", str(proc.pid)], capture_output=True, text=True).stdout.split()
        assert len(children) >= 2, children  # the emulator, the daemon (and the hub)
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        t0 = time.monotonic()
        alive = children
        while alive and time.monotonic() - t0 < 20:
            time.sleep(0.2)
            alive = [c for c in alive if os.path.exists(f"/proc/{c}") and
                     "zombie" not in open(f"/proc/{c}/status").read().lower()]
        assert not alive, f"left running after the orchestrator was killed: {alive}"
        outcome = read_meta(db).get("outcome", "")
        assert outcome.startswith("stopped: SIGTERM"), outcome
    finally:
        if proc.poll() is None:
            proc.kill()


@pytest.mark.twoproc
@pytest.mark.skipif(__import__("os").geteuid() != 0, reason="mounting a small tmpfs (a full disk) needs root")
def test_identify_over_the_bus_on_a_full_disk_says_why(tmp_path):
    """The segments' directory on a disk with no room: the daemon refuses to start (its database would not fit),
    identify exits 1 with the daemon's own reason in its message, and nothing is left running."""
    import subprocess
    import sys

    from vvdyno_rt.runtime.procs import child_env

    mnt = tmp_path / "full"
    mnt.mkdir()
    m = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=300k", "tmpfs", str(mnt)], capture_output=True, text=True)
    if m.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {m.stderr.strip()}")
    try:
        r = subprocess.run([sys.executable, "-m", "vvdyno_rt", "identify", "-c", RIG, "--passive-s", "5",
                            "--vehicle-s", "5", "--interface", "remote"], capture_output=True, text=True, timeout=120,
                           env=child_env(TMPDIR=str(mnt)))
        assert r.returncode == 1, r.stderr[-2000:]
        assert "the daemon exited (2:" in r.stderr and "MB free" in r.stderr, r.stderr[-2000:]
        assert "Traceback" not in r.stderr
        left = subprocess.run(["pgrep", "-f", str(mnt)], capture_output=True, text=True).stdout.split()
        assert not left, left
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)
