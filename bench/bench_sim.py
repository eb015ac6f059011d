"""Real-time factor of the offline sim on full UDDS (x0.65), and the per-tick cost split.

    python bench/bench_sim.py [--duration S] [--with-db]
Prints one JSON object. Target: realtime_factor >= 100 (at least 50). Compare runs on one machine, in one run.
"""

import argparse
import json
import tempfile
import time
from pathlib import Path

from vvdyno_rt.offline import sim
from vvdyno_rt.config import Config, PlantConfig
from vvdyno_rt.control.core import Controller
from vvdyno_rt.plant.model import Plant


def per_tick_split(n: int = 100_000) -> dict:
    cfg, pc = Config(), PlantConfig()
    dt = cfg.loop.dt_s
    plant = Plant(pc, cfg.vehicle, dt)
    ctl = Controller.from_config(cfg)
    w, tm, dp = plant.measure()
    ctl.reset(w, tm, dp)
    t0 = time.perf_counter()
    for _ in range(n):
        ctl.step(w, tm, dp)
    t_ctl = (time.perf_counter() - t0) / n
    t0 = time.perf_counter()
    for _ in range(n):
        plant.step(-0.1)
    t_plant = (time.perf_counter() - t0) / n
    return {"controller_step_us": t_ctl * 1e6, "plant_step_us": t_plant * 1e6}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=None, help="seconds (default: full UDDS, 1369 s)")
    ap.add_argument("--with-db", action="store_true", help="also time a run that writes the run database")
    a = ap.parse_args()
    out = {"cycle": "udds x0.65", **per_tick_split()}
    r = sim.run(Config(), PlantConfig(), duration_s=a.duration)
    out["realtime_factor"] = r.metrics["realtime_factor"]
    out["wall_s"] = r.metrics["wall_s"]
    out["steps"] = r.metrics["steps"]
    out["torque_err_true_lowpass_std_nm"] = r.metrics["torque_err_true_lowpass_std_nm"]
    out["speed_track_rms_rpm"] = r.metrics["speed_track_rms_rpm"]
    if a.with_db:
        with tempfile.TemporaryDirectory() as d:
            rd = sim.run(Config(), PlantConfig(), duration_s=a.duration, db_path=Path(d) / "b.sqlite")
            out["realtime_factor_with_db"] = rd.metrics["realtime_factor"]
    out["target_realtime_factor"] = 100
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
