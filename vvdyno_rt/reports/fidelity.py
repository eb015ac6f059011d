"""Road fidelity on the plant's own clock (docs/run-database.md#metrics), for real-time runs.

Road fidelity compares the shaft speed with the speed the same true vehicle torque would give on the road
(eq. 4). Both come from the plant, so the comparison belongs on the plant's time base: one row of the emulator's
truth per plant step, each step ``dt`` of its physics. The daemon's ticks are the wrong base: a tick the schedule
skipped (an overrun) is a missing row, and integrating the road model over the daemon's rows with a fixed ``dt``
drops that much time each gap (what `metrics.compute` does, exact only for an offline sim, where every tick is a
plant step); integrating over the daemon's wall-clock time instead mixes the plant's late steps with real time.

The demo copies the emulator's truth into the run database (table ``plant_truth``, rundb.store_plant_truth) so
that `report` computes the same number from the same rows; :func:`road_fidelity` is used by both.
"""

from __future__ import annotations

import numpy as np

from vvdyno_rt.units import RPM_RAD_S

def road_fidelity(cfg, truth: dict, dt_s: float, t_mono_from_ns: float | None = None,
                  t_mono_to_ns: float | None = None, skip_s: float = 1.0) -> dict:
    """Road fidelity over the plant steps between two CLOCK_MONOTONIC instants (the daemon's RUNNING window):
    the road model integrated step by step on the plant's clock from the true shaft speed at the window's start.
    ``skip_s`` of start-up are left out of the statistics, as in metrics.compute. Returns rms/max rpm, the plant
    time and error arrays (``t_plant_s`` from the window's first step) and the plant steps missing in the truth."""
    from vvdyno_rt.control.vehicle import RoadLoad, road_speed

    k, tm = truth["k"], truth["t_mono_ns"]
    sel = np.ones(len(k), dtype=bool)
    if t_mono_from_ns is not None:
        sel &= tm >= t_mono_from_ns
    if t_mono_to_ns is not None:
        sel &= tm <= t_mono_to_ns
    kk = k[sel]
    if len(kk) < 10:
        return {"road_fidelity_rms_rpm": None, "road_fidelity_max_rpm": None, "plant_steps": int(len(kk))}
    w, tv = truth["w_true_rad_s"][sel], truth["t_veh_true_nm"][sel]
    # the plant's clock: step k is k*dt of its physics; a step missing from the truth (never, unless the file
    # lost rows) is integrated over as one longer step so its time is not lost
    steps = np.diff(kk, prepend=kk[0] - 1).astype(int)
    missing = int((steps - 1).clip(min=0).sum())
    t_plant = (kk - kk[0]) * dt_s
    w_road = road_speed(RoadLoad.from_config(cfg.vehicle), cfg.vehicle.j_veh_kgm2, tv, float(w[0]), t=t_plant)
    i0 = int(np.searchsorted(t_plant, skip_s))
    e = (w - w_road) / RPM_RAD_S
    es = e[i0:] if i0 < len(e) - 10 else e
    return {"road_fidelity_rms_rpm": float(np.sqrt(np.mean(es ** 2))), "road_fidelity_max_rpm": float(np.max(np.abs(es))),
            "road_fidelity_clock": "plant", "plant_steps": int(len(kk)), "plant_steps_missing": missing,
            "t_plant_s": t_plant, "t_mono_ns": tm[sel], "e_road_rpm": e, "skip_s": skip_s}
