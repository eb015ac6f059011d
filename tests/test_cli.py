"""design and check: what they print, and that a bad design or config exits 2."""

import json

import pytest

from vvdyno_rt.cli import main


def run_json(capsys, argv):
    rc = main(argv)
    out = capsys.readouterr().out
    return rc, json.loads(out)


def test_design_json_reports_the_checks(capsys):
    rc, d = run_json(capsys, ["design", "--json"])
    assert rc == 0
    assert d["structure"] == "series"
    assert d["checks"]["closed_loop_vs_T0_max_rel_err"] < 1e-6
    assert d["checks"]["c_discrete_vs_continuous_max_rel_err_below_100_rad_s"] < 0.01
    assert d["checks"]["discrete"]["stable"] and d["checks"]["discrete"]["max_pole_radius"] < 1
    assert d["checks"]["discrete"]["phase_margin_deg"] > 45
    assert len(d["C_discrete"]["num"]) == 3


def test_design_paper_literal_prints_eq19(capsys, tmp_path):
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    rc = main(["design", "-c", str(root / "config/paper-rig.yaml"), "-c", str(root / "config/paper-literal.yaml")])
    out = capsys.readouterr().out
    assert rc == 0
    assert "158.7 * (s^2 + 5.9 s + 4.5) / (s^2 + 20 s)" in out
    assert "overrides the synthesized 35.27" in out


def test_design_unstable_exits_2(capsys):
    rc = main(["design", "--set", "controller.feedback.omega_n_rad_s=3000", "--set", "controller.feedback.zeta=0.1"])
    assert rc == 2
    assert "unstable" in capsys.readouterr().err


def test_design_prewarp_beyond_nyquist_exits_2(capsys):
    rc = main(["design", "--set", "loop.rate_hz=100", "--set", "controller.feedback.omega_n_rad_s=400"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "Nyquist" in err and "loop.rate_hz=100" in err


def test_check_bus_load_and_rt(capsys):
    rc, d = run_json(capsys, ["check", "--json"])
    assert rc == 0
    bl = d["bus_load"]
    # two 1 ms frames + two 10 ms frames at 1 Mbit/s: 24.4 % nominal, 29.7 % worst case (111 / 135 bits a frame)
    assert bl["total_nominal"] == pytest.approx(0.2442, abs=1e-3)
    assert bl["total_worst"] == pytest.approx(0.297, abs=1e-3)
    assert not bl["warning"]
    assert "sched_fifo" in d["rt"]["steps"]
    rc, d = run_json(capsys, ["check", "--json", "--no-rt-probe", "--set", "can.bitrate=500000"])
    assert rc == 0 and d["bus_load"]["warning"]
    assert any("bus load" in w for w in d["warnings"])


def test_check_warns_about_control_without_a_key_and_autostart(capsys, control_key, tmp_path):
    rc, d = run_json(capsys, ["check", "--json", "--no-rt-probe"])
    assert rc == 0 and any("no can.control_key_file" in w for w in d["warnings"])
    rc, d = run_json(capsys, ["check", "--json", "--no-rt-probe", "--set", "supervisor.autostart=true"])
    assert any("autostart" in w for w in d["warnings"])
    rc, d = run_json(capsys, ["check", "--json", "--no-rt-probe", "--set", f"can.control_key_file={control_key[0]}"])
    assert rc == 0 and not any("control_key_file" in w or "autostart" in w for w in d["warnings"])
    assert d["control"]["auth"] and d["control"]["enable_timeout_ms"] == 500.0
    bad = tmp_path / "open.key"
    bad.write_text("00" * 16)
    bad.chmod(0o644)
    assert main(["check", "--no-rt-probe", "--set", f"can.control_key_file={bad}"]) == 2
    assert "can.control_key_file" in capsys.readouterr().err


def test_check_bad_config_exits_2(capsys):
    assert main(["check", "--set", "can.interface=nonsense"]) == 2
    assert "can.interface" in capsys.readouterr().err


def test_an_existing_run_database_is_refused(tmp_path, capsys):
    db = tmp_path / "one.sqlite"
    assert main(["sim", "--duration", "0.5", "--db", str(db), "--json"]) == 0
    size = db.stat().st_size
    capsys.readouterr()
    assert main(["sim", "--duration", "0.5", "--db", str(db), "--json"]) == 2
    err = capsys.readouterr().err
    assert str(db) in err and "already exists" in err
    assert db.stat().st_size == size  # untouched
    assert main(["run", "--interface", "virtual", "--channel", "x", "--db", str(db)]) == 2


def test_check_rt_steps_say_why_they_are_skipped(capsys):
    rc, d = run_json(capsys, ["check", "--json"])
    for name, step in d["rt"]["steps"].items():
        if isinstance(step, dict) and step.get("status") == "skipped":
            assert step.get("detail"), (name, step)  # "not requested: ..." rather than nothing


@pytest.mark.skipif(__import__("os").path.exists("/sys/class/net/can0"), reason="this machine has a can0")
def test_check_with_a_bus_that_is_not_there_fails(capsys):
    rc, d = run_json(capsys, ["check", "--json", "--no-rt-probe", "--interface", "socketcan", "--channel", "can0"])
    assert rc == 1
    assert d["bus"]["opened"] is False and any("can0" in f and "cannot open" in f for f in d["failures"])


def test_check_listens_to_the_bus_it_is_given(capsys, tmp_path):
    """The emulator alone on the relay sends TorqueCell (1 ms) and DynoStatus (10 ms): both seen, E2E clean; a
    silent relay is a failure naming the missing messages."""
    import subprocess
    import sys

    from vvdyno_rt.bus.hub import CanHub

    with CanHub("check-bus", log_path=tmp_path / "hub.log") as url:
        rc, d = run_json(capsys, ["check", "--json", "--no-rt-probe", "--interface", "remote", "--channel", url,
                                  "--listen", "0.5"])
        assert rc == 1 and {f.split(" ")[0] for f in d["failures"]} == {"TorqueCell", "DynoStatus"}
        assert d["bus"]["messages"]["TorqueCell"]["rate_status"] == "missing"
        emu = subprocess.Popen([sys.executable, "-m", "vvdyno_rt", "emulate", "--interface", "remote", "--channel", url],
                               stdout=subprocess.DEVNULL, stderr=open(tmp_path / "emu.log", "wb"))
        try:
            for _ in range(3):  # the emulator's start (imports) takes ~1 s: listen until it is there
                rc, d = run_json(capsys, ["check", "--json", "--no-rt-probe", "--interface", "remote", "--channel", url,
                                          "--listen", "2"])
                if d["bus"]["messages"]["TorqueCell"]["frames"] > 100:
                    break
        finally:
            emu.terminate()
            emu.wait(10)
    assert rc == 0, d["failures"]
    m = d["bus"]["messages"]
    assert m["TorqueCell"]["expected"] and m["TorqueCell"]["e2e_errors"] == 0 and m["TorqueCell"]["rate_hz"] > 0
    assert m["DynoStatus"]["expected"] and m["DynoStatus"]["e2e_errors"] == 0 and m["DynoStatus"]["frames"] > 0
    assert m["TorqueCell"]["expected_hz"] == 1000.0 and m["DynoStatus"]["expected_hz"] == 100.0
