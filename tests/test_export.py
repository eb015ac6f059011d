"""vvdyno-rt export: CSV (round-trips to the same numbers, meta sidecar) and MF4 (reopens with asammdf)."""

import csv
import json
import sys

import numpy as np
import pytest

from vvdyno_rt import export, sim
from vvdyno_rt.cli import main
from vvdyno_rt.config import Config, PlantConfig
from vvdyno_rt.rundb import SAMPLE_COLUMNS, read_meta, read_samples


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
    assert ev[0] == "start" and ev[-1] == "stop" and set(ev[1:-1]) == {"state"}  # the supervisor's start-up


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
