"""Torque fidelity across the spectrum: ours (config/paper-rig.yaml), the paper as printed
(config/paper-literal.yaml) and the noise-aware layer (config/noise-aware.yaml) in the same conditions, the table of
docs/measurements.md.

    python bench/bench_fidelity.py [--duration S] [--seed N] [--plant-set k=v ...] [--set k=v ...] [--cycle NAME]

Every number is from the emulator's truth (metrics.compute): the full-band eq. 5 error (no filter), its bands
(one-segment periodogram, the bands add up in quadrature to the full band), its mean, the same error through the
10 Hz zero-phase low-pass (the paper's method, blind above it), the speed tracking and the dyno torque noise
(std of the true dyno torque above 10 Hz). --plant-set goes to the emulator (e.g. torque_cell.noise_std_nm=0.6,
shaft.resonance_hz=12: the compliant-shaft table of docs/measurements.md, with the fault and the resonance guard's fallback time),
--set to all controllers. Prints one JSON object; default: full UDDS x 0.65, seed 1.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from vvdyno_rt.offline import sim  # noqa: E402
from vvdyno_rt.config import load_config, load_plant  # noqa: E402
from vvdyno_rt.cycles import load_cycle  # noqa: E402

CONTROLLERS = {
    "ours": [ROOT / "config/paper-rig.yaml"],
    "paper_literal": [ROOT / "config/paper-rig.yaml", ROOT / "config/paper-literal.yaml"],
    "noise_aware": [ROOT / "config/paper-rig.yaml", ROOT / "config/noise-aware.yaml"],
}
PLANT = [ROOT / "config/plant/paper-rig.yaml"]
ROW_KEYS = ("torque_err_true_fullband_std_nm", "torque_err_true_below_10hz_std_nm", "torque_err_true_above_10hz_std_nm",
            "torque_err_true_mean_nm", "torque_err_true_lowpass_std_nm", "speed_track_rms_rpm", "speed_track_max_rpm",
            "dyno_torque_noise_nm", "u_noise_above_10hz", "road_fidelity_rms_rpm", "observer_err_std_nm",
            "u_saturated_fraction", "cell_oscillation_max_nm", "resonance_fallback_at_s", "fault", "fault_t_s")


def one(name: str, sets: list[str], plant_sets: list[str], seed: int, duration: float | None, cycle: str | None) -> dict:
    cfg = load_config(CONTROLLERS[name], sets)
    pc = load_plant(PLANT, plant_sets)
    pc.seed = seed
    d = pc.driver
    cyc = load_cycle(cycle or d.cycle, d.speed_scale, d.min_speed_mps)
    m = sim.run(cfg, pc, duration_s=duration, cycle=cyc).metrics
    row = {k: m.get(k) for k in ROW_KEYS}
    row["bands_nm"] = m.get("torque_err_true_bands_nm")
    row["realtime_factor"] = m.get("realtime_factor")
    return row


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=None, help="seconds (default: the whole cycle)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--cycle", default=None)
    ap.add_argument("--set", action="append", default=[], help="controller override for both (dotted.path=value)")
    ap.add_argument("--plant-set", action="append", default=[], help="emulator override (dotted.path=value)")
    ap.add_argument("--only", choices=sorted(CONTROLLERS), help="run one controller only")
    a = ap.parse_args()
    out: dict = {"cycle": a.cycle or "plant default (udds x0.65)", "seed": a.seed, "duration_s": a.duration,
                 "plant_set": a.plant_set, "set": a.set}
    for name in CONTROLLERS:
        if a.only and name != a.only:
            continue
        out[name] = one(name, a.set, a.plant_set, a.seed, a.duration, a.cycle)
    for name in ("ours", "noise_aware"):
        if name in out and "paper_literal" in out:
            o, p = out[name], out["paper_literal"]
            out[f"{name}_vs_paper_literal"] = {
                "fullband": o["torque_err_true_fullband_std_nm"] / p["torque_err_true_fullband_std_nm"],
                "above_10hz": o["torque_err_true_above_10hz_std_nm"] / p["torque_err_true_above_10hz_std_nm"],
                "dyno_torque_noise": o["dyno_torque_noise_nm"] / p["dyno_torque_noise_nm"]}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
