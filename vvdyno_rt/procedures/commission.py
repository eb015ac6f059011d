"""Commissioning a rig in one sitting (docs/procedures.md#commission), offline on the emulator:

    identify -> tare -> design -> model check -> verify inertia | coastdown | response -> report

  identify   the excitation through the supervised tick and the least-squares fit (identify.py); the fragment
             (rig.* and controller.feedback.model) is written to DIR/rig-identified.yaml and layered on the config
             for every step after it
  tare       a start at rest (the emulator's cycle at 0 m/s): the supervisor's tare must take the cell's zero
             (status done, within supervisor.tare_max_offset_nm of the configured offset)
  design     the feedback synthesized from the identified model: the discrete closed loop stable, phase margin
             >= MIN_PHASE_MARGIN_DEG and gain margin >= MIN_GAIN_MARGIN_DB
  model      `check`'s comparison of the controller's model with the identified physics (no warning)
  verify     the three 40 CFR 1066 procedures with the identified config, each its own run database and report
             (verify_report.py) under DIR/verify-<kind>/
A failed identify, tare or design leaves the procedures not run (FAIL, "not run: ... failed").
DIR/report.md lists each step against its criterion; DIR/identify_fit.png shows the fit (the measured speed and
the model's, per segment, and the residual); commission.json holds everything. Passed only when every step passed.
The emulator's true parameters are printed beside the identified ones: offline, the truth is known.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import yaml

from vvdyno_rt.procedures import identify as ident
from vvdyno_rt.offline import sim
from vvdyno_rt.procedures import runner, verify
from vvdyno_rt.reports import verify_report
from vvdyno_rt.config import Config, PlantConfig, dump_yaml, load
from vvdyno_rt.control.from_config import design as design_of
from vvdyno_rt.units import RPM_RAD_S

MIN_PHASE_MARGIN_DEG = 45.0
MIN_GAIN_MARGIN_DB = 6.0
STEPS = ("identify", "tare", "design", "model", "verify inertia", "verify coastdown", "verify response", "report")


class CommissionError(Exception):
    """A step could not run at all (not a failed criterion: that is a FAIL in the result)."""


def _fit_figure(traces: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, len(traces), figsize=(6.5 * len(traces), 6), squeeze=False, sharex="col")
    for i, tr in enumerate(traces):
        a, r = axes[0][i], axes[1][i]
        a.plot(tr["t"], tr["w_meas"] / RPM_RAD_S, color="tab:blue", lw=0.8, label="measured (torque cell)")
        a.plot(tr["t"], tr["w_model"] / RPM_RAD_S, color="tab:orange", lw=0.8, ls="--", label="identified model")
        a.set_title(f"{tr['kind']} segment", fontsize=10)
        a.set_ylabel("shaft speed [rpm]")
        a.grid(alpha=0.3)
        a.legend(fontsize=8)
        res = (tr["w_model"] - tr["w_meas"]) / RPM_RAD_S
        r.plot(tr["t"], res, color="0.3", lw=0.6)
        r.set_title(f"residual: RMS {float(np.sqrt(np.mean(res**2))):.3g} rpm", fontsize=9)
        r.set_xlabel("time in the segment [s]")
        r.set_ylabel("model - measured [rpm]")
        r.grid(alpha=0.3)
    fig.suptitle("identification: the model's speed (2 s output-error pieces) against the measured", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def commission(cfg: Config, pc: PlantConfig, out_dir: str | Path, *, inertia_runs: int = 5, seed: int = 1,
               progress: Callable[[int, str], None] | None = None) -> dict:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    steps: list[dict] = []

    def step(i: int) -> None:
        if progress is not None:
            progress(i, STEPS[i])

    # 1 identify
    step(0)
    try:
        plan = ident.plan(cfg, seed=seed)
        segs = ident.run_excitation(cfg, pc, plan)
    except ident.IdentifyError as e:
        raise CommissionError(f"identify: {e}") from None
    fr = ident.fit(segs, cfg)
    truth = ident.plant_truth(pc, cfg)
    ok_fit = not any("did not converge" in n or "singular" in n for n in fr.notes)
    frag = ident.fragment(fr.params, cfg)
    frag_path = out / "rig-identified.yaml"
    frag_path.write_text("# vvdyno-rt commission: the rig identified on the emulator (layer: -c rig.yaml -c this)\n"
                         + yaml.safe_dump(frag, sort_keys=False))
    params = {k: {"identified": fr.params[k], "ci95": fr.ci95[k], "emulator": truth[k],
                  "error_pct": 100.0 * (fr.params[k] - truth[k]) / truth[k] if truth[k] else math.nan}
              for k in ident.PARAMS}
    steps.append({"step": "identify", "pass": ok_fit, "criterion": "the fit converged, every parameter identifiable",
                  "params": params, "residuals": fr.residuals, "delay_samples": fr.delay_samples, "notes": fr.notes,
                  "fragment": str(frag_path)})
    _fit_figure(ident.fit_traces(segs, fr.params, fr.delay_samples, cfg), out / "identify_fit.png")
    cfg_id = load(Config, [frag_path], [], base=cfg.model_dump(mode="json"))
    (out / "config-commissioned.yaml").write_text(dump_yaml(cfg_id))

    # 2 tare: a start at rest
    step(1)
    rest = pc.model_copy(deep=True)
    rest.driver.min_speed_mps = 0.0
    rest.driver.cycle = "udds"  # its first 20 s are at rest
    r = sim.run(cfg_id, rest, duration_s=max(3.0, cfg_id.supervisor.tare_window_s + 1.0))
    tare = r.metrics["tare"]
    steps.append({"step": "tare", "pass": tare.get("status") == "done",
                  "criterion": f"the zero taken at rest within {cfg_id.supervisor.tare_max_offset_nm:g} N m of the "
                               f"configured offset ({cfg_id.controller.sensors.torque_offset_nm:g} N m)",
                  **tare, "emulator_offset_nm": pc.torque_cell.offset_nm})

    # 3 design
    step(2)
    des = design_of(cfg_id)
    d = des.checks["discrete"]
    pm, gm = d.get("phase_margin_deg"), d.get("gain_margin_db")
    steps.append({"step": "design", "pass": bool(d["stable"]) and pm is not None and pm >= MIN_PHASE_MARGIN_DEG
                  and (gm is None or gm >= MIN_GAIN_MARGIN_DB),
                  "criterion": f"discrete closed loop stable, PM >= {MIN_PHASE_MARGIN_DEG:g} deg, "
                               f"GM >= {MIN_GAIN_MARGIN_DB:g} dB",
                  "stable": bool(d["stable"]), "phase_margin_deg": pm, "gain_margin_db": gm,
                  "crossover_rad_s": d.get("crossover_rad_s"), "max_pole_radius": d.get("max_pole_radius"),
                  "model": {"k": cfg_id.controller.feedback.model.k, "p1": cfg_id.controller.feedback.model.p1,
                            "p2": cfg_id.controller.feedback.model.p2}})

    # 4 the controller's model against the identified physics (check's warning)
    step(3)
    mc = ident.model_vs_rig(cfg_id)
    warn = ident.model_vs_rig_warning(mc)
    steps.append({"step": "model", "pass": warn is None, "criterion": "check: the controller's model agrees with the "
                  "rig's physics", "warning": warn, **{k: v for k, v in mc.items() if isinstance(v, (int, float, str))}})

    # 5 the verification procedures with the identified config -- not on a rig whose model, zero or loop failed
    reports = {}
    blocking = [s["step"] for s in steps if not s["pass"] and s["step"] in ("identify", "tare", "design")]
    for i, kind in enumerate(("inertia", "coastdown", "response"), start=4):
        step(i)
        if blocking:
            steps.append({"step": f"verify {kind}", "pass": False, "criterion": _CRITERIA[kind],
                          "error": f"not run: {', '.join(blocking)} failed (fix that first)"})
            continue
        db = out / f"verify-{kind}.sqlite"
        if db.exists():
            db.unlink()
        rec = runner.Recorder(db, kind, cfg_id, pc)
        try:
            if kind == "inertia":
                res = verify.inertia(cfg_id, pc, runs=inertia_runs, seed0=seed, recorder=rec)
            elif kind == "coastdown":
                res = verify.coastdown(cfg_id, pc, seed0=seed, recorder=rec)
            else:
                res = verify.response(cfg_id, pc, seed=seed, recorder=rec)
        except runner.VerifyError as e:
            rec.finish({"pass": False, "error": str(e)})
            steps.append({"step": f"verify {kind}", "pass": False, "criterion": _CRITERIA[kind], "error": str(e)})
            continue
        res["runner"] = "offline"
        res["db"] = str(db)
        rec.finish(res)
        rep = verify_report.make(db, out / f"verify-{kind}")
        reports[kind] = rep
        steps.append({"step": f"verify {kind}", "pass": bool(res["pass"]), "goal_met": res.get("goal_met"),
                      "criterion": _CRITERIA[kind], "results": len(res["results"]),
                      "report": rep["report"], "figures": [f"verify-{kind}/{f}" for f in rep["figures"]],
                      "worst": _worst(kind, res)})

    step(7)
    passed = all(s["pass"] for s in steps)
    result = {"pass": passed, "steps": steps, "out": str(out), "config": str(out / "config-commissioned.yaml"),
              "fragment": str(frag_path), "report": str(out / "report.md")}
    (out / "commission.json").write_text(json.dumps(result, indent=2, default=float) + "\n")
    (out / "report.md").write_text(_markdown(result, cfg_id))
    return result


_CRITERIA = {
    "inertia": "§1066.265: every run's mean acceleration within ±1 % of F / M_eff (goal ±0.25 %)",
    "coastdown": "§1066.270: every 10 mph band's force within ±max(9 N, 1 %) of A + B v + C v² (goal ±1 %)",
    "response": "§1066.245: the dyno torque settled into ±10 % of each step within 100 ms (goal 50 ms)",
}


def _worst(kind: str, res: dict) -> str:
    rs = res["results"]
    if not rs:
        return "no results"
    if kind == "inertia":
        r = max(rs, key=lambda x: x["max_abs_error_pct"])
        return f"{r['direction']} {r['rate_mph_s']:g} mph/s: {r['max_abs_error_pct']:.3f} % (limit {r['tolerance_pct']:g} %)"
    if kind == "coastdown":
        r = max(rs, key=lambda x: abs(x["error_n"]) / x["tolerance_n"])
        return f"{r['band_mph'][0]:g}-{r['band_mph'][1]:g} mph: {r['error_n']:+.2f} N (limit ±{r['tolerance_n']:.1f} N)"
    r = max(rs, key=lambda x: x["settling_s"] / x["tolerance_s"])
    return f"{r['rate_mph_s']:g} mph/s {r['edge']}: {r['settling_s'] * 1e3:.0f} ms (limit {r['tolerance_s'] * 1e3:.0f} ms)"


def _markdown(res: dict, cfg: Config) -> str:
    v = "PASS" if res["pass"] else "FAIL"
    md = [f"# commissioning: {v}", "", f"- vehicle: {cfg.vehicle.name}; configuration written: "
          f"`{Path(res['config']).name}` (the identified fragment `{Path(res['fragment']).name}` layered on the rig's)",
          "- offline, on the emulator: its true parameters are known and listed beside the identified ones", "",
          "| step | criterion | result | verdict |", "|---|---|---|---|"]
    for s in res["steps"]:
        if s["step"] == "identify":
            worst = max(s["params"].items(), key=lambda kv: abs(kv[1]["error_pct"]) if math.isfinite(kv[1]["error_pct"]) else 0)
            got = f"worst parameter {worst[0]} {worst[1]['error_pct']:+.2f} % from the emulator's"
        elif s["step"] == "tare":
            z = s.get("measured_nm")
            got = (f"{s.get('status')}: zero {z:.4f} N m (emulator {s['emulator_offset_nm']:g}), std {s.get('std_nm')} N m "
                   f"over {s.get('samples')} samples" if z is not None else f"{s.get('status')}: {s.get('reason', '')}")
        elif s["step"] == "design":
            got = f"stable {s['stable']}, PM {s['phase_margin_deg']:.1f} deg, GM {s['gain_margin_db']:.1f} dB" \
                if s["phase_margin_deg"] is not None and s["gain_margin_db"] is not None else f"stable {s['stable']}"
        elif s["step"] == "model":
            got = s["warning"] or "no warning"
        else:
            got = s.get("error") or s.get("worst", "")
        md.append(f"| {s['step']} | {s['criterion']} | {got} | {'PASS' if s['pass'] else 'FAIL'} |")
    ident_step = res["steps"][0]
    md += ["", "## identified parameters", "", "| parameter | identified | 95 % CI | emulator | error |", "|---|---|---|---|---|"]
    for k, p in ident_step["params"].items():
        ci = f"±{p['ci95']:.3g}" if math.isfinite(p["ci95"]) else "fixed"
        md.append(f"| {k} | {p['identified']:.6g} | {ci} | {p['emulator']:.6g} | {p['error_pct']:+.3f} % |")
    md += ["", "![identification fit](identify_fit.png)", "",
           "The identification: each segment's measured shaft speed and the identified model's (the fit's output error "
           "over 2 s pieces), and the residual below.", ""]
    for s in res["steps"]:
        if s["step"].startswith("verify") and s.get("figures"):
            md += [f"## {s['step']}: {'PASS' if s['pass'] else 'FAIL'}", "", f"Its own report: `{Path(s['report']).parent.name}/report.md`.", ""]
            md += [f"![{s['step']}]({f})" for f in s["figures"]] + [""]
    return "\n".join(md)
