"""vvdyno-rt report: figures, metrics.json (metrics + timing + drive-trace excursions) and report.md."""

import json
import subprocess
import sys

import numpy as np
import pytest

from vvdyno_rt.reports import metrics, report

from vvdyno_rt.offline import sim
from vvdyno_rt.cli import main
from vvdyno_rt.config import Config, PlantConfig
from vvdyno_rt.telemetry.rundb import SAMPLE_COLUMNS, RunDB, read_meta, read_samples
from vvdyno_rt.units import MPH_MPS

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def sim_db(tmp_path_factory):
    db = tmp_path_factory.mktemp("report") / "sim.sqlite"
    sim.run(Config(), PlantConfig(), duration_s=30.0, db_path=db)  # idle, then UDDS's first launch at 20 s
    return db


def _crafted(src, dst):
    """A 'real-time' run from a sim run: 300 WAIT/READY ticks first, measured timing, and a cycle that is
    3 mph above the vehicle for 5 s (one drive-trace excursion)."""
    s = read_samples(src)
    n = len(s["t_s"])
    rng = np.random.default_rng(0)
    s["state"] = np.where(np.arange(n) < 300, 1, 2).astype(float)
    s["period_us"] = 1000.0 + rng.normal(0, 20, n)
    s["compute_us"] = 120.0 + rng.gamma(2.0, 20.0, n)
    bump = (s["t_s"] >= 10.0) & (s["t_s"] < 15.0)
    s["v_cycle_mps"] = s["v_cycle_mps"] + np.where(bump, 3.0 * MPH_MPS, 0.0)
    meta = read_meta(src)
    with RunDB(dst) as db:
        for k, v in meta.items():
            db.set_meta(k, v)
        db.set_meta("mode", "daemon")
        rows = np.column_stack([s[c] for c in SAMPLE_COLUMNS]).tolist()
        db.insert_samples(rows)
    return dst


def test_report_of_a_sim_run_through_the_cli(sim_db, capsys):
    rc = main(["report", str(sim_db)])
    assert rc == 0
    out_dir = sim_db.parent / "sim-report"  # default: <stem>-report next to the database
    text = capsys.readouterr().out
    assert "drive trace: 0 excursion(s)" in text
    for f in ("fig08_speed.png", "fig09_torque.png", "fig10_errors.png", "fig11_effort.png", "trace.png",
              "road_fidelity.png", "error_spectrum.png"):
        data = (out_dir / f).read_bytes()
        assert data[:8] == PNG and len(data) > 20000, f
    assert not (out_dir / "timing.png").exists()  # sim: no wall-clock timing
    m = json.loads((out_dir / "metrics.json").read_text())
    s = read_samples(sim_db)
    running = s["state"] == 2  # report and sim both measure the RUNNING ticks
    ref = metrics.compute(Config(), {k: v[running] for k, v in s.items()}, 0.001)
    for k in ("speed_track_rms_rpm", "torque_err_meas_lowpass_std_nm", "road_fidelity_rms_rpm", "driver_err_std_rpm"):
        assert m[k] == pytest.approx(ref[k], rel=1e-9), k
    assert m["trace"]["available"] and m["trace"]["count"] == 0 and m["trace"]["excursions"] == []
    assert "period_p99_us" not in m
    md = (out_dir / "report.md").read_text()
    for f in ("fig08_speed.png", "fig09_torque.png", "fig10_errors.png", "fig11_effort.png", "road_fidelity.png", "error_spectrum.png"):
        assert f"]({f})" in md
    assert "| speed tracking" in md and "paper: 2 N m std" in md
    assert "Loop timing" in md and "compute_us is NULL" in md


def test_report_running_only_timing_and_excursions(sim_db, tmp_path):
    db = _crafted(sim_db, tmp_path / "rt.sqlite")
    res = report.make(db, tmp_path / "out")
    m = res["metrics"]
    assert m["samples_total"] == 30000 and m["samples_running"] == 30000 - 300 == m["steps"]
    assert any("not RUNNING" in n for n in m["notes"])
    # metrics over the RUNNING samples only
    s = read_samples(db)
    run = {k: v[s["state"] == 2] for k, v in s.items()}
    assert m["speed_track_rms_rpm"] == pytest.approx(metrics.compute(Config(), run, 0.001)["speed_track_rms_rpm"])
    assert m["period_p50_us"] == pytest.approx(1000.0, abs=3) and m["compute_p99_us"] > m["compute_p50_us"]
    assert (tmp_path / "out" / "timing.png").read_bytes()[:8] == PNG
    tr = m["trace"]
    assert tr["count"] == 1
    (e,) = tr["excursions"]
    # 3 mph above for 10..15 s, +-2 mph within +-1 s: outside from ~11 s to ~14 s, ~1 mph beyond
    assert 10.5 < e["start_s"] < 11.5 and 13.5 < e["end_s"] < 14.5
    assert e["max_beyond_mph"] == pytest.approx(1.0, abs=0.15)
    md = (tmp_path / "out" / "report.md").read_text()
    assert "](timing.png)" in md and "Drive-trace excursions: " in md


def test_report_bad_inputs(tmp_path, capsys):
    assert main(["report", str(tmp_path / "missing.sqlite")]) == 2
    bad = tmp_path / "bad.sqlite"
    bad.write_bytes(b"not a database at all" * 10)
    assert main(["report", str(bad)]) == 2
    empty = tmp_path / "empty.sqlite"
    RunDB(empty).close()
    assert main(["report", str(empty)]) == 2
    assert "no samples" in capsys.readouterr().err


def test_matplotlib_is_optional(monkeypatch, sim_db, tmp_path):
    # the core (and the CLI parser) never imports matplotlib
    code = ("import sys, vvdyno_rt.cli as c, vvdyno_rt.offline.sim, vvdyno_rt.procedures.verify, vvdyno_rt.reports.export; c.build_parser(); "
            "print('matplotlib' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "False"
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # as if not installed
    with pytest.raises(report.ReportError, match="pip install 'vvdyno-rt\\[report\\]'"):
        report.make(sim_db, tmp_path / "x")


def test_a_database_from_before_the_dyno_side_truth_column_still_reports(sim_db, tmp_path):
    """Run databases written before w_dyno_true_rad_s existed: read as NULL there (rigid-shaft metrics, the same
    numbers); a samples table missing any other column is an error that names it."""
    import shutil
    import sqlite3

    old = tmp_path / "old.sqlite"
    shutil.copy(sim_db, old)
    con = sqlite3.connect(old)
    con.execute("ALTER TABLE samples DROP COLUMN w_dyno_true_rad_s")
    con.commit()
    con.close()
    s = read_samples(old)
    assert np.all(np.isnan(s["w_dyno_true_rad_s"])) and len(s["t_s"]) == len(read_samples(sim_db)["t_s"])
    new_m, old_m = report.compute_metrics(report.load_run(sim_db)), report.compute_metrics(report.load_run(old))
    assert old_m["torque_err_true_fullband_std_nm"] == new_m["torque_err_true_fullband_std_nm"]
    assert old_m["torque_err_true_at"] == "vehicle side (rigid shaft)"
    con = sqlite3.connect(old)
    con.execute("ALTER TABLE samples DROP COLUMN u_fb")
    con.commit()
    con.close()
    with pytest.raises(ValueError, match="u_fb"):
        read_samples(old)
    assert main(["report", str(old), "--out", str(tmp_path / "r")]) == 2
