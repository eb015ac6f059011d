"""Road fidelity on the plant's own clock: exact for a plant that is the road, whatever ticks the daemon missed."""

import numpy as np

from vvdyno_rt.reports import metrics as M
from vvdyno_rt.config import Config
from vvdyno_rt.reports.fidelity import road_fidelity
from vvdyno_rt.telemetry.rundb import read_plant_truth, store_plant_truth


def _road_plant(cfg, n, dt):
    """A 'plant' that is exactly the road: w_true integrated from T_veh with the road model, one row a step."""
    t = np.arange(n) * dt
    t_veh = 40.0 + 30.0 * np.sin(2 * np.pi * 0.2 * t)
    w = M.road_speed(cfg, t_veh, 13.0, dt)
    return {"k": np.arange(n, dtype=float), "t_mono_ns": 1e9 + t * 1e9, "w_true_rad_s": w, "t_veh_true_nm": t_veh}


def test_plant_clock_is_exact_where_the_daemon_rows_are_not(tmp_path):
    cfg, dt, n = Config(), 1e-3, 20000
    tr = _road_plant(cfg, n, dt)
    rf = road_fidelity(cfg, tr, dt)
    assert rf["road_fidelity_rms_rpm"] < 1e-9 and rf["plant_steps_missing"] == 0
    # the daemon's rows: 104 ticks missing in 30 gaps (as in the issue); the one-row-one-period integration loses
    # that time and reports an error the plant never had
    rng = np.random.default_rng(1)
    gaps = rng.choice(np.arange(1000, n - 10), 30, replace=False)
    drop = np.unique(np.concatenate([g + np.arange(k) for g, k in zip(gaps, rng.integers(1, 7, 30))]))
    keep = np.setdiff1d(np.arange(n), drop)
    w_rows = M.road_speed(cfg, tr["t_veh_true_nm"][keep], float(tr["w_true_rad_s"][0]), dt)
    e_rows = (tr["w_true_rad_s"][keep] - w_rows) / M.RPM_RAD_S
    assert np.max(np.abs(e_rows)) > 0.1  # the old metric on the daemon's rows: a spurious error
    # stored in a run database and read back: the same number
    import sqlite3

    db = tmp_path / "run.sqlite"
    con = sqlite3.connect(db)
    con.execute("CREATE TABLE meta(key TEXT PRIMARY KEY, value TEXT)")
    con.commit()
    con.close()
    assert store_plant_truth(db, tr, dt) == n
    tr2, dt2 = read_plant_truth(db)
    assert dt2 == dt and road_fidelity(cfg, tr2, dt2)["road_fidelity_rms_rpm"] < 1e-9


def test_a_lost_plant_row_is_integrated_over_not_dropped():
    cfg, dt, n = Config(), 1e-3, 5000
    tr = _road_plant(cfg, n, dt)
    keep = np.ones(n, dtype=bool)
    keep[2000:2005] = False
    rf = road_fidelity(cfg, {k: v[keep] for k, v in tr.items()}, dt)
    assert rf["plant_steps_missing"] == 5
    assert rf["road_fidelity_max_rpm"] < 0.01  # a 6 ms step of the Euler road model: tiny, not the lost 5 ms
