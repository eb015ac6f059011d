"""vvdyno-rt export: CSV (round-trips to the same numbers, meta sidecar) and MF4 (reopens with asammdf)."""

import csv
import json
import sys

import numpy as np
import pytest

from vvdyno_rt.reports import export

from vvdyno_rt.offline import sim
from vvdyno_rt.cli import main
from vvdyno_rt.config import Config, PlantConfig
from vvdyno_rt.telemetry.rundb import SAMPLE_COLUMNS, read_meta, read_samples


@pytest.fixture(scope="module")
def db(tmp_path_factory):
    path = tmp_path_factory.mktemp("export") / "run.sqlite"
    sim.run(Config(), PlantConfig(), duration_s=3.0, db_path=path)  # compute_us is NULL in a sim run
    return path


def test_csv_round_trips_to_the_same_numbers(db, tmp_path):
    res = export.to_csv(db, tmp_path / "run.csv")
    assert res["rows"] == 3000
    with open(tmp_path / "run.csv", newline="") as fh:
        header = next(csv.reader(fh))
    assert header == list(SAMPLE_COLUMNS)  # the names carry the units (t_s, w_rad_s, t_meas_nm, dp_pa ...)
    back = export.read_csv(tmp_path / "run.csv")
    ref = read_samples(db)
    for c in SAMPLE_COLUMNS:
        assert np.array_equal(back[c], ref[c], equal_nan=True), c
    assert np.all(np.isnan(back["compute_us"]))
    side = json.loads((tmp_path / "run.meta.json").read_text())
    assert side["meta"] == read_meta(db) and side["meta"]["mode"] == "sim"
    assert side["units"]["w_rad_s"] == "rad/s" and side["units"]["t_meas_nm"] == "N*m" and side["units"]["u"] == "1"
    ev = [e["event"] for e in side["events"]]
    # the supervisor's start-up (and the tare skipped: the default cycle starts rolling)
    assert ev[0] == "start" and ev[-1] == "stop" and "state" in ev and set(ev[1:-1]) == {"state", "tare_skipped"}


def test_mf4_reopens_with_the_same_signals_and_values(db, tmp_path):
    from asammdf import MDF

    out = tmp_path / "run.mf4"
    res = export.to_mf4(db, out)
    assert res["channels"] == len(SAMPLE_COLUMNS) - 1 and res["master"] == "t_s"
    ref = read_samples(db)
    with MDF(str(out)) as mdf:
        names = {ch.name for grp in mdf.groups for ch in grp.channels}
        assert names == set(SAMPLE_COLUMNS)  # t_s is the master channel, the others one channel each
        for c in SAMPLE_COLUMNS:
            if c == "t_s":
                continue
            sig = mdf.get(c)
            assert len(sig.samples) == 3000, c
            assert sig.unit == export.unit_of(c), c
            assert np.array_equal(np.asarray(sig.samples, dtype=float), ref[c], equal_nan=True), c
            assert np.array_equal(sig.timestamps, ref["t_s"]), c
        assert mdf.get("tick").samples.dtype.kind == "i"
        assert mdf.get("dp_pa").unit == "Pa" and mdf.get("period_us").unit == "us" and mdf.get("v_cycle_mps").unit == "m/s"
        data, _name, _md5 = mdf.extract_attachment(0)
        assert json.loads(data)["meta"]["mode"] == "sim"
    back = export.read_mf4(out)
    assert np.array_equal(back["t_s"], ref["t_s"])


def test_cli_export_default_paths_and_errors(db, capsys, monkeypatch):
    assert main(["export", str(db), "--to", "csv"]) == 0
    assert db.with_suffix(".csv").is_file() and db.with_suffix(".meta.json").is_file()
    assert main(["export", str(db), "--to", "mf4", "--json"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["out"] == str(db.with_suffix(".mf4")) and res["rows"] == 3000
    assert main(["export", str(db.parent / "nope.sqlite"), "--to", "csv"]) == 2
    monkeypatch.setitem(sys.modules, "asammdf", None)  # as if the optional extra were not installed
    assert main(["export", str(db), "--to", "mf4"]) == 2
    assert "pip install 'vvdyno-rt[mf4]'" in capsys.readouterr().err


def test_csv_in_engineering_units_renames_and_converts(db, tmp_path):
    ref = read_samples(db)
    out = tmp_path / "eng.csv"
    assert main(["export", str(db), "--to", "csv", "--units", "engineering", "--out", str(out)]) == 0
    with open(out, newline="") as fh:
        header = next(csv.reader(fh))
    # converted columns carry their new unit in the name; N*m, s, U and the integer columns stay
    assert header[:4] == ["tick", "t_s", "w_rpm", "w_v_rpm"] and "dp_bar" in header and "v_cycle_kmh" in header
    assert "w_true_rpm" in header and "t_meas_nm" in header and "u" in header and "w_rad_s" not in header
    back = export.read_csv(out)
    # independent of the code's factors: 1 rad/s = 9.5493 rpm, 1 bar = 1e5 Pa, 1 m/s = 3.6 km/h
    assert np.allclose(back["w_rpm"], ref["w_rad_s"] * 60 / (2 * np.pi), rtol=1e-12, equal_nan=True)
    assert np.allclose(back["dp_bar"], ref["dp_pa"] / 1e5, rtol=1e-12)
    assert np.allclose(back["v_cycle_kmh"], ref["v_cycle_mps"] * 3.6, rtol=1e-12)
    assert np.array_equal(back["t_meas_nm"], ref["t_meas_nm"]) and np.array_equal(back["tick"], ref["tick"])
    side = json.loads((tmp_path / "eng.meta.json").read_text())
    assert side["unit_system"] == "engineering" and side["units"]["w_rpm"] == "rpm"
    assert side["units"]["dp_bar"] == "bar" and side["stored_as"]["dp_bar"] == "dp_pa"
    # US: the rig's nominal 2100 psi supply reads back as ~2100 psi
    out_us = tmp_path / "us.csv"
    assert export.to_csv(db, out_us, units="engineering-us")["units"] == "engineering-us"
    us = export.read_csv(out_us)
    assert 1500 < np.median(us["dp_psi"]) < 2600 and np.allclose(us["v_cycle_mph"], ref["v_cycle_mps"] / 0.44704)


def test_mf4_in_engineering_units_and_a_bad_unit_system(db, tmp_path, capsys):
    from asammdf import MDF

    out = tmp_path / "eng.mf4"
    export.to_mf4(db, out, units="engineering-us")
    with MDF(str(out)) as mdf:
        assert mdf.get("w_rpm").unit == "rpm" and mdf.get("dp_psi").unit == "psi" and mdf.get("v_cycle_mph").unit == "mph"
        assert mdf.get("t_meas_nm").unit == "N*m"
    back = export.read_mf4(out, units="engineering-us")
    assert np.allclose(back["w_rpm"], read_samples(db)["w_rad_s"] * 60 / (2 * np.pi), rtol=1e-12)
    with pytest.raises(export.ExportError, match="--units 'furlongs'"):
        export.to_csv(db, tmp_path / "x.csv", units="furlongs")
    assert not (tmp_path / "x.csv").exists()
    with pytest.raises(SystemExit) as e:
        main(["export", str(db), "--to", "csv", "--units", "furlongs"])
    assert e.value.code == 2 and "--units" in capsys.readouterr().err


def test_a_closed_run_database_is_one_file_and_readers_leave_none_beside_it(db, tmp_path):
    import sqlite3

    with sqlite3.connect(db) as con:  # settled by RunDB.close: out of WAL mode
        assert con.execute("PRAGMA journal_mode").fetchone()[0] == "delete"
    export.to_csv(db, tmp_path / "one.csv")
    read_samples(db)
    assert not db.with_name(db.name + "-wal").exists() and not db.with_name(db.name + "-shm").exists()
