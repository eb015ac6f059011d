"""Run identity (docs/run-database.md#meta): `run --test-id --operator --vehicle-id` (or the config's run: section)
in the run's meta, every journal line of the daemon, the report's header and the exports."""

from __future__ import annotations

import json
import subprocess
import sys
from argparse import Namespace

import pytest

from vvdyno_rt.cli.run import with_run_identity
from vvdyno_rt.config import Config, load_config
from vvdyno_rt.errors import InputError
from vvdyno_rt.telemetry.rundb import read_meta


def _args(**kw):
    return Namespace(**{"test_id": None, "operator": None, "vehicle_id": None, **kw})


def test_the_options_are_text_over_the_config_and_bad_text_names_the_option():
    cfg = load_config([], ["run.operator=bob"])
    c = with_run_identity(cfg, _args(test_id="0012", vehicle_id="WDB 123"))
    assert (c.run.test_id, c.run.operator, c.run.vehicle_id) == ("0012", "bob", "WDB 123")  # 0012 is not 12
    assert with_run_identity(cfg, _args()) is cfg
    with pytest.raises(InputError, match=r"--test-id 'a\\nb': expected at most 64 printable"):
        with_run_identity(cfg, _args(test_id="a\nb"))
    with pytest.raises(InputError, match="--vehicle-id"):
        with_run_identity(cfg, _args(vehicle_id="x" * 65))
    assert Config().run.given() == {}


@pytest.mark.twoproc
def test_the_identity_is_in_the_meta_the_journal_the_report_and_the_exports(tmp_path):
    from twoproc import HUB_STALE_MS, Rig, finish, kill_spawned, pair
    from vvdyno_rt.bus.hub import CanHub

    hub = CanHub("identity", log_path=tmp_path / "hub.log", rt_priority=60)
    url = hub.start()
    rig = Rig("remote", url, stale_ms=HUB_STALE_MS)
    db = tmp_path / "run.sqlite"
    try:
        pr = pair(tmp_path, ["emulate", *rig.sets(), *rig.bus_args(), "--cycle", "udds"],
                  ["run", *rig.sets(), *rig.bus_args(), "--db", str(db), "--autostart", "--duration", "3",
                   "--test-id", "T-0012", "--operator", "Ada L.", "--vehicle-id", "VIN 123"])
        assert pr.daemon.wait(120) == 0
        finish(pr.emulator)
    finally:
        kill_spawned()
        hub.stop()
    meta = read_meta(db)
    assert (meta["test_id"], meta["operator"], meta["vehicle_id"]) == ("T-0012", "Ada L.", "VIN 123")
    lines = [json.loads(x) for x in (tmp_path / "daemon.log").read_text().splitlines() if x.startswith("{")]
    own = [x for x in lines if x.get("proc") != "logger"]  # the logger process keeps its own lines
    assert own and all(x.get("test_id") == "T-0012" and x.get("vehicle_id") == "VIN 123" for x in own), own[:3]
    out = tmp_path / "rep"
    r = subprocess.run([sys.executable, "-m", "vvdyno_rt", "report", str(db), "--out", str(out)],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    head = (out / "report.md").read_text().splitlines()[:4]
    assert "Test **T-0012**, operator **Ada L.**, vehicle **VIN 123**" in head
    for fmt in ("csv", "mf4"):
        dest = tmp_path / f"run.{fmt}"
        r = subprocess.run([sys.executable, "-m", "vvdyno_rt", "export", str(db), "--to", fmt, "--out", str(dest)],
                           capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
    side = json.loads((tmp_path / "run.meta.json").read_text())  # the CSV's sidecar
    assert side["meta"]["test_id"] == "T-0012" and side["meta"]["operator"] == "Ada L."
    from asammdf import MDF

    mdf = MDF(tmp_path / "run.mf4")
    assert "test_id T-0012" in mdf.header.comment and "vehicle_id VIN 123" in mdf.header.comment
    data = mdf.extract_attachment(0)[0]  # the meta JSON embedded in the file
    assert json.loads(data)["meta"]["operator"] == "Ada L."
