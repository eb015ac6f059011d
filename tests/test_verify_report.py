"""`report` on a verify run database: the procedure's own report, each segment on its own against its tolerance
(not the run report of segments joined end to end)."""

import json
import sqlite3

import numpy as np
import pytest

from vvdyno_rt.reports import report, verify_report
from vvdyno_rt.cli import main

pytest.importorskip("matplotlib", reason="the report needs matplotlib (the report extra)")


@pytest.fixture(scope="module")
def dbs(tmp_path_factory):
    d = tmp_path_factory.mktemp("vrep")
    out = {}
    for kind, extra in (("response", []), ("inertia", ["--rates", "1", "--decel-rates", "2", "--runs", "2"]),
                        ("coastdown", [])):
        out[kind] = d / f"{kind}.sqlite"
        assert main(["verify", kind, "--db", str(out[kind]), "--json", *extra]) in (0, 1)
    return out


def test_response_report_takes_each_step_on_its_own(dbs, tmp_path):
    res = report.make(dbs["response"], tmp_path / "rep")
    assert res["figures"] == ["response_steps.png"] and (tmp_path / "rep" / "response_steps.png").stat().st_size > 10_000
    v = json.loads((tmp_path / "rep" / "verify.json").read_text())
    md = (tmp_path / "rep" / "report.md").read_text()
    assert md.startswith(f"# verify response: {'PASS' if v['pass'] else 'FAIL'}")
    for r in v["results"]:  # one table row per step, its settling time next to the 100 / 50 ms limit and goal
        assert f"| {r['rate_mph_s']:g} mph/s {r['edge']} " in md and f"{r['settling_s'] * 1e3:.0f} ms | 100 / 50 ms" in md
    # the segments are cut where the recorder put them: in each, the true dyno torque steps at the result's t_step
    meta, res_, segs, s = verify_report.load(dbs["response"])
    for r in v["results"]:
        seg = next(g for g in segs if g["rate_mph_s"] == r["rate_mph_s"])
        x = verify_report._segment(s, seg)
        assert x["t_s"][0] == pytest.approx(0.0, abs=1e-9) and len(x["t_s"]) == seg["tick1"] - seg["tick0"]
        before = np.mean(x["t_dyno_true_nm"][(x["t_s"] > r["t_step_s"] - 0.05) & (x["t_s"] < r["t_step_s"])])
        after = np.mean(x["t_dyno_true_nm"][(x["t_s"] > r["t_step_s"] + 0.2) & (x["t_s"] < r["t_step_s"] + 0.3)])
        assert abs((after - before) - r["t_dyno_step_nm"]) < 0.25 * abs(r["t_dyno_step_nm"])


def test_inertia_and_coastdown_reports_list_every_result_against_its_tolerance(dbs, tmp_path):
    res = report.make(dbs["inertia"], tmp_path / "ri")
    assert res["figures"] == ["inertia_errors.png", "inertia_speeds.png"]
    md = (tmp_path / "ri" / "report.md").read_text()
    v = res["verify"]
    assert len(v["results"]) == 2 and all(len(r["runs"]) == 2 for r in v["results"])
    for r in v["results"]:
        assert f"| {r['direction']} | {r['rate_mph_s']:g} mph/s | 2 | {r['mean_error_pct']:+.4f} % |" in md
    res = report.make(dbs["coastdown"], tmp_path / "rc")
    md = (tmp_path / "rc" / "report.md").read_text()
    rows = [line for line in md.splitlines() if line.startswith("| ") and " mph | " in line]
    assert len(rows) == len(res["verify"]["results"]) >= 5 and all("PASS" in r or "FAIL" in r for r in rows)


def test_cli_report_on_verify_db_and_an_unfinished_one(dbs, tmp_path, capsys):
    assert main(["report", str(dbs["response"]), "--out", str(tmp_path / "c")]) == 0
    assert "response_steps.png" in capsys.readouterr().out
    bad = tmp_path / "unfinished.sqlite"
    bad.write_bytes(dbs["response"].read_bytes())
    with sqlite3.connect(bad) as con:  # as if the verify run had been killed before its result was written
        con.execute("DELETE FROM meta WHERE key = 'verify_json'")
    assert main(["report", str(bad), "--out", str(tmp_path / "u")]) == 2
    err = capsys.readouterr().err
    assert "verify_json missing" in err and "did not finish" in err


def test_verify_text_says_which_settling_time_counts_and_design_says_where_k_comes_from(capsys):
    assert main(["verify", "response", "--no-db"]) in (0, 1)
    out = capsys.readouterr().out
    step_lines = [line for line in out.splitlines() if ": settling " in line]
    assert step_lines and all("the one counted" in line and "not counted" in line for line in step_lines)
    assert main(["design"]) == 0
    out = capsys.readouterr().out
    assert "k_source: model" in out and "K = k J_shaft / a" in out and "116.8" in out  # the rig's 116.8 beside 126.5
    assert main(["design", "--set", "controller.feedforward.k_source=rig"]) == 0
    out = capsys.readouterr().out
    assert "K 116.8 N·m/U" in out and "k_source: rig" in out
