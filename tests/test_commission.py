"""`vvdyno-rt commission` (docs/procedures.md#commission): identify -> tare -> design -> model check -> the three verification
procedures -> a report, offline on the emulator. On the paper rig and on another rig (the config's rig is the
paper's; the emulator's is not) everything passes with the parameters found within 3 % of the emulator's; a
torque cell whose zero is off beyond the tare limit fails the commissioning and the procedures are not run."""

import json
from pathlib import Path

import pytest

from vvdyno_rt.cli import main

pytest.importorskip("matplotlib", reason="the report needs matplotlib (the report extra)")

ROOT = Path(__file__).resolve().parents[1]
RIG = str(ROOT / "config/paper-rig.yaml")
PLANT = str(ROOT / "config/plant/paper-rig.yaml")
OTHER = ["plant.shaft.j_dyno_kgm2=0.35", "plant.actuator.displacement_max_cc_per_rev=75",
         "plant.actuator.swash_time_constant_s=0.12", "plant.shaft.damping_nms_per_rad=0.15"]


def commission(tmp_path: Path, name: str, sets: list[str], capsys) -> tuple[int, dict, Path]:
    out = tmp_path / name
    argv = ["commission", "-c", RIG, "--plant", PLANT, "--out", str(out), "--runs", "1", "--json"]
    for x in sets:
        argv += ["--set", x]
    rc = main(argv)
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    return rc, res, out


@pytest.mark.parametrize("name,sets", [("paper", []), ("other", OTHER)])
def test_commission_passes_and_writes_the_report(tmp_path, capsys, name, sets):
    rc, res, out = commission(tmp_path, name, sets, capsys)
    steps = {s["step"]: s for s in res["steps"]}
    assert rc == 0 and res["pass"], [(s["step"], s["pass"], s.get("error")) for s in res["steps"]]
    assert list(steps) == ["identify", "tare", "design", "model", "verify inertia", "verify coastdown", "verify response"]
    for k in ("k_pump_nm_per_u", "k_motor_nm_per_u", "a_rad_s", "damping_nms_per_rad", "j_dyno_kgm2"):
        p = steps["identify"]["params"][k]
        assert abs(p["error_pct"]) < 3.0, (k, p)
    assert steps["tare"]["status"] == "done" and abs(steps["tare"]["offset_nm"]) < 0.05
    assert steps["design"]["stable"] and steps["design"]["phase_margin_deg"] >= 45
    md = (out / "report.md").read_text()
    assert md.startswith("# commissioning: PASS") and md.count("| PASS |") == 7
    assert (out / "identify_fit.png").stat().st_size > 10_000
    for kind in ("inertia", "coastdown", "response"):
        assert (out / f"verify-{kind}" / "report.md").is_file() and steps[f"verify {kind}"]["figures"]
        for f in steps[f"verify {kind}"]["figures"]:
            assert (out / f).is_file() and f"]({f})" in md
    # the configuration it writes is the identified one, and it loads
    assert main(["check", "-c", str(out / "config-commissioned.yaml")]) in (0, 1)
    capsys.readouterr()


def test_a_cell_zero_beyond_the_tare_limit_fails_and_the_procedures_are_not_run(tmp_path, capsys):
    rc, res, out = commission(tmp_path, "offset", ["plant.torque_cell.offset_nm=7"], capsys)
    steps = {s["step"]: s for s in res["steps"]}
    assert rc == 1 and not res["pass"]
    assert not steps["tare"]["pass"] and steps["tare"]["status"] == "failed"
    assert steps["tare"]["measured_nm"] == pytest.approx(7.0, abs=0.1) and steps["tare"]["offset_nm"] == 0.0
    for kind in ("inertia", "coastdown", "response"):
        assert not steps[f"verify {kind}"]["pass"] and "not run: tare failed" in steps[f"verify {kind}"]["error"]
    assert (out / "report.md").read_text().startswith("# commissioning: FAIL")
