"""The one tick (tick.py) every mode runs, the control core standing alone, and the supervisor offline."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from vvdyno_rt.offline import sim
from vvdyno_rt.config import Config, PlantConfig, load_config
from vvdyno_rt.flags import FLAG_NO_NEW_CELL, Fault, State
from vvdyno_rt.telemetry.rundb import read_events, read_samples

ROOT = Path(__file__).resolve().parents[1]

STANDALONE = r"""
import sys
for m in ("can", "scipy", "yaml", "pydantic", "cantools", "structlog"):
    sys.modules[m] = None  # importing any of them now raises ImportError
from vvdyno_rt.control.core import Controller
from vvdyno_rt.control.params import (ControllerParams, FeedbackParams, FeedforwardParams, LimitsParams,
                                      ObserverParams, RoadLoadParams, VehicleParams)
p = ControllerParams(
    dt_s=1e-3, j_shaft_kgm2=0.25, dp_nominal_pa=1.448e7,
    vehicle=VehicleParams(j_veh_kgm2=8.4375, road=RoadLoadParams(147.1, 0.0, 0.42, 0.0, 0.1, 0.075)),
    observer=ObserverParams(0.0064, 500.0, 3),
    feedforward=FeedforwardParams(k_nm_per_u=126.5, a_rad_s=5.6028, damping_nms_per_rad=0.0743, lambda_rad_s=300.0),
    feedback=FeedbackParams(), limits=LimitsParams())
ctl = Controller(p)
ctl.reset(100.0, 11.0, 1.448e7)
s = ctl.step(100.0, 11.0, 1.448e7)
print(type(s).__name__, s._fields, -1.0 <= s.u <= 1.0, sorted(m for m in ("can", "scipy", "yaml", "pydantic") if sys.modules.get(m)))
"""


def test_control_core_imports_and_steps_with_numpy_alone():
    out = subprocess.run([sys.executable, "-c", STANDALONE], capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split()[0] == "Step" and "True" in out.stdout and out.stdout.strip().endswith("[]"), out.stdout
    # the issue's own check
    one = subprocess.run([sys.executable, "-c", "import sys; sys.modules['can'] = None; import vvdyno_rt.control.core"],
                         capture_output=True, text=True, cwd=ROOT)
    assert one.returncode == 0, one.stderr


def test_numpy_expm_matches_scipy():
    from scipy.linalg import expm as sp_expm

    from vvdyno_rt.control.linalg import expm

    rng = np.random.default_rng(3)
    for scale in (1e-4, 0.01, 0.5, 3.0, 40.0):
        a = rng.normal(size=(5, 5)) * scale
        ref = sp_expm(a)
        assert np.max(np.abs(expm(a) - ref)) <= 1e-12 * np.max(np.abs(ref)), scale


def test_controller_params_from_config_and_from_params_are_the_same_controller():
    from vvdyno_rt.control.core import Controller
    from vvdyno_rt.control.from_config import controller

    cfg = load_config([ROOT / "config" / "paper-rig.yaml"])
    a, b = Controller.from_config(cfg), Controller(controller(cfg))
    for ctl in (a, b):
        ctl.reset(80.0, 10.0, 1.45e7)
    for k in range(500):
        w = 80.0 + 0.01 * k
        assert a.step(w, 10.0 + 0.02 * k, 1.45e7) == b.step(w, 10.0 + 0.02 * k, 1.45e7)


def test_sim_runs_the_supervisor_start_up_is_recorded(tmp_path):
    res = sim.run(Config(), PlantConfig(), duration_s=2.0, db_path=tmp_path / "s.sqlite")
    st = read_samples(res.db)["state"].astype(int)
    # WAIT_SENSORS for fresh_ticks, READY for one tick, then RUNNING to the end: not a constant RUNNING
    first_ready = int(np.argmax(st == State.READY))
    first_run = int(np.argmax(st == State.RUNNING))
    assert st[0] == State.WAIT_SENSORS and 0 < first_ready < first_run and np.all(st[first_run:] == State.RUNNING)
    ev = [(e, d) for _, _, e, d in read_events(res.db) if e == "state"]
    assert [(d["from"], d["to"]) for _, d in ev] == [("WAIT_SENSORS", "READY"), ("READY", "RUNNING")]
    s = read_samples(res.db)
    assert np.all(s["u"][:first_run] == 0.0)  # the safe command before RUNNING
    assert res.metrics["running_ticks"] == len(st) - first_run and res.final_state == "RUNNING"


def test_offline_stale_sensor_faults_through_the_daemons_tick(tmp_path):
    """The torque cell falls silent in the plant at t = 3 s: the supervisor (the same Tick as the daemon's)
    faults STALE_SENSOR once stale_ms passed, the command goes to the safe value, the fault latches."""
    cfg = Config()
    pc = PlantConfig.model_validate({"faults": {"cell_silent_from_s": 3.0}})
    res = sim.run(cfg, pc, duration_s=5.0, db_path=tmp_path / "f.sqlite")
    assert res.fault == "STALE_SENSOR" and res.final_state == "FAULT"
    s = read_samples(res.db)
    t, st, flags, u = s["t_s"], s["state"].astype(int), s["flags"].astype(int), s["u"]
    i_fault = int(np.argmax(st == State.FAULT))
    t_fault = t[i_fault]
    # the plant's clock starts when the supervisor reaches RUNNING (a dozen ticks): the cell stops at 3 s of it
    t_silent = t[int(np.argmax(flags & FLAG_NO_NEW_CELL))]
    assert 3.0 <= t_silent < 3.05
    assert t_fault - t_silent == pytest.approx(cfg.supervisor.stale_ms / 1000.0, abs=2 * cfg.loop.dt_s)
    assert np.all(st[i_fault:] == State.FAULT) and np.all(u[i_fault:] == cfg.controller.limits.safe_u)
    faults = [d for _, lv, e, d in read_events(res.db) if e == "fault"]
    assert faults[0]["fault"] == "STALE_SENSOR" and faults[0]["code"] == int(Fault.STALE_SENSOR)
    # the plant saw U = 0 from the fault on (the drive is not enabled): its true shaft coasts on the vehicle
    assert res.metrics["fault"] == "STALE_SENSOR" and res.metrics["fault_t_s"] == pytest.approx(t_fault)


def test_offline_overspeed_faults_and_the_cli_says_so(tmp_path):
    out = subprocess.run([sys.executable, "-m", "vvdyno_rt", "sim", "--duration", "60", "--json",
                          "--set", "supervisor.overspeed_rpm=400", "--db", str(tmp_path / "o.sqlite")],
                         capture_output=True, text=True, cwd=tmp_path)
    m = json.loads(out.stdout)
    assert m["fault"] == "OVERSPEED" and m["final_state"] == "FAULT", m
    s = read_samples(tmp_path / "o.sqlite")
    i = int(np.argmax(s["state"] == State.FAULT))
    assert abs(s["w_rad_s"][i]) * 60 / (2 * np.pi) > 400.0 - 1e-9 and np.all(s["u"][i:] == 0.0)
