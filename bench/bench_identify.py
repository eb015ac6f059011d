"""Identify a plant variant, then drive the full UDDS (x 0.65, the plant config's driver) with the controller
designed from the identified model and with the one designed from the plant's true parameters; prints JSON:
the identified vs true parameters and both runs' torque error (torque_err_true_lowpass_std_nm, full band).

    python bench/bench_identify.py [--variant NAME] [--duration S]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import yaml

from vvdyno_rt.procedures import identify as ident
from vvdyno_rt.offline import sim
from vvdyno_rt.config import load_config, load_plant

ROOT = Path(__file__).resolve().parents[1]
VARIANTS = {
    "paper": [],
    "j_dyno": ["shaft.j_dyno_kgm2=0.55"],
    "displacement": ["actuator.displacement_max_cc_per_rev=85", "actuator.efficiency_pumping=0.9",
                     "actuator.efficiency_motoring=0.72"],
    "swash": ["actuator.swash_time_constant_s=0.07"],
    "damping": ["shaft.damping_nms_per_rad=0.25"],
    "combined": ["shaft.j_dyno_kgm2=0.35", "actuator.displacement_max_cc_per_rev=75",
                 "actuator.swash_time_constant_s=0.12", "shaft.damping_nms_per_rad=0.15"],
}


def configs(variant: list[str], work: Path):
    base = [str(ROOT / "config/paper-rig.yaml")]
    cfg0 = load_config(base)
    pc = load_plant([str(ROOT / "config/plant/paper-rig.yaml")], variant)
    res = ident.identify(cfg0, pc)
    truth = ident.plant_truth(pc, cfg0)
    f_id, f_true = work / "identified.yaml", work / "true.yaml"
    f_id.write_text(yaml.safe_dump(res["fragment"]))
    f_true.write_text(yaml.safe_dump(ident.fragment(truth, cfg0)))
    return res, truth, pc, load_config(base + [str(f_id)]), load_config(base + [str(f_true)]), load_config(base)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--variant", choices=sorted(VARIANTS), default="combined")
    ap.add_argument("--duration", type=float, default=None, help="seconds of the cycle (default: all)")
    a = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        res, truth, pc, cfg_id, cfg_true, cfg_paper = configs(VARIANTS[a.variant], Path(d))
        t_id = time.perf_counter() - t0
        out = {"variant": a.variant, "sets": VARIANTS[a.variant], "identify_s": t_id,
               "params": {k: {"identified": res["params"][k], "ci95": res["ci95"][k], "true": truth[k],
                              "error_pct": 100 * (res["params"][k] / truth[k] - 1)} for k in ident.PARAMS},
               "controller_model": res["controller_model"]}
        for name, cfg in (("identified", cfg_id), ("true", cfg_true), ("paper_model", cfg_paper)):
            t0 = time.perf_counter()
            r = sim.run(cfg, pc, duration_s=a.duration)
            m = r.metrics
            out[name] = {k: m.get(k) for k in ("torque_err_true_lowpass_std_nm", "torque_err_true_fullband_std_nm",
                                               "speed_track_rms_rpm")} | {"fault": r.fault, "wall_s": time.perf_counter() - t0}
        ti, tt = out["identified"]["torque_err_true_lowpass_std_nm"], out["true"]["torque_err_true_lowpass_std_nm"]
        out["lowpass_ratio_identified_over_true"] = ti / tt
    json.dump(out, sys.stdout, indent=1, default=float)
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
