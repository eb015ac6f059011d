"""Config: presets equal the embedded defaults, layering, --set, and errors that name file, field and expectation."""

from pathlib import Path

import pytest
import yaml

from vvdyno_rt.cli import main
from vvdyno_rt.config import Config, ConfigError, PlantConfig, lbf_to_si, load_config, load_plant, si_to_lbf

ROOT = Path(__file__).resolve().parents[1]


def test_paper_rig_preset_is_the_embedded_default():
    assert load_config([ROOT / "config/paper-rig.yaml"]) == Config()


def test_plant_preset_is_the_embedded_default():
    assert load_plant([ROOT / "config/plant/paper-rig.yaml"]) == PlantConfig()


def test_paper_rig_k_is_eq10():
    cfg = Config()
    # eq. 10: a K / J = 2595
    assert cfg.rig.a_rad_s * cfg.rig.k_nm_per_u / cfg.rig.j_shaft_kgm2 == pytest.approx(2595, rel=1e-3)
    assert cfg.rig.j_shaft_kgm2 == pytest.approx(0.25)
    assert cfg.vehicle.j_veh_kgm2 == pytest.approx(8.4375)
    assert cfg.rig.j_shaft_kgm2 / cfg.vehicle.j_veh_kgm2 == pytest.approx(0.0296, abs=1e-3)


def test_layering_later_wins_and_set_wins_over_files(tmp_path):
    a = tmp_path / "a.yaml"
    b = tmp_path / "b.yaml"
    a.write_text("vehicle: {mass_kg: 1800, wheel_radius_m: 0.33}\n")
    b.write_text("vehicle: {mass_kg: 2000}\n")
    cfg = load_config([a, b], ["vehicle.final_drive_ratio=3.5"])
    assert cfg.vehicle.mass_kg == 2000  # b over a
    assert cfg.vehicle.wheel_radius_m == 0.33  # a kept where b is silent
    assert cfg.vehicle.final_drive_ratio == 3.5
    assert load_config([a, b], ["vehicle.mass_kg=1234"]).vehicle.mass_kg == 1234


@pytest.mark.parametrize(
    "text, where, what",
    [
        ("controller:\n  feedback:\n    omega_n: 20\n", "controller.feedback.omega_n", "unknown key"),
        ("vehicle:\n  mass_kg: heavy\n", "vehicle.mass_kg", "valid number"),
        ("vehicle:\n  mass_kg: -5\n", "vehicle.mass_kg", "expected 10 ≤ value ≤ 100000"),  # a mass has a physical range now
        ("controller:\n  feedback:\n    structure: parallel\n", "controller.feedback.structure", "'series' or 'paper'"),
        ("vehicle:\n  road_load: {kind: coastdown}\n", "vehicle.road_load", "coastdown road load needs"),
    ],
)
def test_bad_values_name_file_field_and_expectation(tmp_path, text, where, what):
    f = tmp_path / "bad.yaml"
    f.write_text(text)
    with pytest.raises(ConfigError) as ei:
        load_config([f])
    msg = str(ei.value)
    assert str(f) in msg and where in msg and what in msg, msg


def test_unknown_key_lists_the_expected_keys(tmp_path):
    f = tmp_path / "bad.yaml"
    f.write_text("rig: {j_dyno: 0.2}\n")
    msg = str(pytest.raises(ConfigError, load_config, [f]).value)
    assert "rig.j_dyno: unknown key" in msg and "j_dyno_kgm2" in msg


def test_yaml_syntax_error_names_line(tmp_path):
    f = tmp_path / "broken.yaml"
    f.write_text("vehicle:\n  mass_kg: 1500\n  wheel_radius_m: [0.3\n")
    msg = str(pytest.raises(ConfigError, load_config, [f]).value)
    assert f"{f}:" in msg and "invalid YAML" in msg


def test_set_error_names_the_override():
    msg = str(pytest.raises(ConfigError, load_config, [], ["loop.rate_hz=fast"]).value)
    assert "--set loop.rate_hz=fast" in msg and "loop.rate_hz" in msg


def test_missing_file():
    msg = str(pytest.raises(ConfigError, load_config, ["/nonexistent/x.yaml"]).value)
    assert "/nonexistent/x.yaml" in msg


def test_coastdown_units_round_trip_and_match_physical():
    a, b, c = lbf_to_si(30.0, 0.5, 0.02)
    assert si_to_lbf(a, b, c) == pytest.approx((30.0, 0.5, 0.02), rel=1e-12)
    assert a == pytest.approx(133.446648, rel=1e-6)
    from vvdyno_rt.control.vehicle import RoadLoad

    phys = Config().vehicle
    m, g = phys.mass_kg, 9.80665
    co = load_config(sets=["vehicle.road_load={kind: coastdown, a_n: %r, b_n_per_mps: 0, c_n_per_mps2: %r}" % (m * g * 0.01, 0.5 * 1.2 * 0.7)]).vehicle
    rp, rc = RoadLoad.from_config(phys), RoadLoad.from_config(co)
    for v in (0.0, 0.05, 1.0, 10.0, 30.0):
        assert rc.force(v) == pytest.approx(rp.force(v), rel=1e-12, abs=1e-12)
    lbf = load_config(sets=["vehicle.road_load={kind: coastdown, a_lbf: 30, b_lbf_per_mph: 0.5, c_lbf_per_mph2: 0.02}"]).vehicle
    assert RoadLoad.from_config(lbf).force(10.0) == pytest.approx(a * 1.0 + b * 10 + c * 100, rel=1e-3)  # tanh(100) = 1


def test_cli_bad_config_exits_2_before_running(tmp_path, capsys):
    f = tmp_path / "bad.yaml"
    f.write_text("vehicle: {mass_kg: -1500}\n")
    db = tmp_path / "run.sqlite"
    assert main(["sim", "-c", str(f), "--duration", "1", "--db", str(db)]) == 2
    err = capsys.readouterr().err
    assert "vehicle.mass_kg" in err and str(f) in err
    assert not db.exists()  # nothing ran


def test_cli_unknown_cycle_and_malformed_csv(tmp_path, capsys):
    assert main(["sim", "--cycle", "nyc-taxi", "--duration", "1", "--no-db"]) == 2
    assert "unknown cycle 'nyc-taxi'" in capsys.readouterr().err
    bad = tmp_path / "trace.csv"
    bad.write_text("time_s,speed_mps\n0,0\n1,1.5\n2,abc\n")
    assert main(["sim", "--cycle", str(bad), "--duration", "1", "--no-db"]) == 2
    assert f"{bad}:4:" in capsys.readouterr().err
    bad.write_text("time,speed\n0,0\n")
    assert main(["sim", "--cycle", str(bad), "--duration", "1", "--no-db"]) == 2
    assert f"{bad}:1:" in capsys.readouterr().err
    bad.write_text("time_s,speed_mps\n0,0\n2,1\n1,1\n")
    assert main(["sim", "--cycle", str(bad), "--duration", "1", "--no-db"]) == 2
    assert "increase" in capsys.readouterr().err


def test_presets_are_valid_yaml_documents():
    for p in (ROOT / "config").rglob("*.yaml"):
        assert isinstance(yaml.safe_load(p.read_text()), dict), p
