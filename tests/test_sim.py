"""Offline closed loop: metrics keys, the run database schema, determinism, and the paper comparison."""

import json
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest

from vvdyno_rt.offline import sim
from vvdyno_rt.config import Config, PlantConfig, load_config
from vvdyno_rt.telemetry.rundb import SAMPLE_COLUMNS, read_meta

ROOT = Path(__file__).resolve().parents[1]
REQUIRED = ["speed_track_rms_rpm", "speed_track_max_rpm", "torque_err_true_fullband_std_nm", "torque_err_true_bands_nm",
            "torque_err_true_mean_nm", "dyno_torque_noise_nm", "torque_err_meas_lowpass_std_nm", "torque_err_true_lowpass_std_nm",
            "road_fidelity_rms_rpm", "driver_err_std_rpm", "u_saturated_fraction", "realtime_factor", "steps", "db"]


def test_sim_cli_json_and_run_database(tmp_path):
    db = tmp_path / "run.sqlite"
    out = subprocess.run([sys.executable, "-m", "vvdyno_rt", "sim", "--duration", "5", "--db", str(db), "--json"],
                         capture_output=True, text=True, cwd=tmp_path, check=True)
    lines = [ln for ln in out.stdout.splitlines() if ln.strip()]
    assert len(lines) == 1  # exactly one JSON object on stdout
    m = json.loads(lines[0])
    for k in REQUIRED:
        assert k in m, k
    assert m["steps"] == 5000 and m["db"] == str(db)
    con = sqlite3.connect(db)
    cols = [r[1] for r in con.execute("PRAGMA table_info(samples)")]
    assert cols == list(SAMPLE_COLUMNS)
    assert con.execute("SELECT COUNT(*) FROM samples").fetchone()[0] == 5000
    assert con.execute("PRAGMA journal_mode").fetchone()[0] == "delete"  # settled at close: one file, no -wal beside it
    assert [r[1] for r in con.execute("PRAGMA table_info(events)")] == ["t_s", "level", "event", "detail_json"]
    ticks = [r[0] for r in con.execute("SELECT tick FROM samples ORDER BY tick")]
    assert ticks == list(range(5000))
    nulls = con.execute("SELECT COUNT(*) FROM samples WHERE w_true_rad_s IS NULL OR v_cycle_mps IS NULL").fetchone()[0]
    assert nulls == 0  # emulated run: the truth is there
    meta = read_meta(db)
    for k in ("config_yaml", "plant_yaml", "version", "started_utc", "mode"):
        assert meta[k], k
    assert meta["mode"] == "sim"
    assert load_config  # config_yaml reloads as a Config
    import yaml

    assert Config.model_validate(yaml.safe_load(meta["config_yaml"])) == Config()


def _rows(db):
    con = sqlite3.connect(db)
    return con.execute("SELECT * FROM samples ORDER BY tick").fetchall()


def test_determinism_same_seed_identical_rows_other_seed_differs(tmp_path):
    a = sim.run(Config(), PlantConfig(seed=7), duration_s=8.0, db_path=tmp_path / "a.sqlite")
    b = sim.run(Config(), PlantConfig(seed=7), duration_s=8.0, db_path=tmp_path / "b.sqlite")
    c = sim.run(Config(), PlantConfig(seed=8), duration_s=8.0, db_path=tmp_path / "c.sqlite")
    ra, rb, rc = _rows(a.db), _rows(b.db), _rows(c.db)
    assert ra == rb
    assert ra != rc
    drop = {"realtime_factor", "wall_s", "db"}
    assert {k: v for k, v in a.metrics.items() if k not in drop} == {k: v for k, v in b.metrics.items() if k not in drop}


def test_cycles_scale_and_floor():
    from vvdyno_rt.cycles import load_cycle

    c = load_cycle("udds", 0.65, 1.0)
    raw = load_cycle("udds")
    assert c.duration_s == 1369 and min(c.v) == 1.0
    assert max(c.v) == pytest.approx(0.65 * max(raw.v))
    assert c.speed_at(240.0) == pytest.approx(0.65 * 25.347168)
    for name in ("hwfet", "us06", "wltc3"):
        assert load_cycle(name).duration_s > 500


def test_road_fidelity_and_driver_on_a_segment():
    r = sim.run(Config(), PlantConfig(), duration_s=120.0).metrics
    assert r["observer_err_std_nm"] < 0.5
    assert r["road_fidelity_rms_rpm"] < 5
    assert r["driver_err_std_rpm"] < 40


def test_default_beats_paper_literal_on_udds_segment():
    """400 s of UDDS x 0.65 (the first two hills and more): our default against the paper's controller as printed.
    The full-cycle numbers are in bench/ and the closing notes."""
    ours = sim.run(Config(), PlantConfig(), duration_s=400.0).metrics
    lit = sim.run(load_config([ROOT / "config/paper-rig.yaml", ROOT / "config/paper-literal.yaml"]), PlantConfig(), duration_s=400.0).metrics
    assert ours["torque_err_true_lowpass_std_nm"] <= 2.0
    assert ours["speed_track_rms_rpm"] <= 3.0
    assert ours["torque_err_true_lowpass_std_nm"] / lit["torque_err_true_lowpass_std_nm"] <= 0.8
    # the paper-method estimate (from the torque cell) agrees with the truth
    assert ours["torque_err_meas_lowpass_std_nm"] == pytest.approx(ours["torque_err_true_lowpass_std_nm"], rel=0.2)
