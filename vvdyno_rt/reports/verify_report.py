"""The report of a `verify` run database: each procedure's own figures and tables, against its tolerances.

A verify database holds the procedure's segments end to end (procedures/runner.py Recorder: ticks renumbered, t_s continuous,
`segments_json` with each segment's tick range, `verify_json` with the full result). A run report of it would
join unrelated segments; this one takes each segment on its own:
  response   one panel per step: the true dyno torque around the step, the +-10 % band of the step around its
             final value, the settling time, the regulation limit (100 ms) and the goal (50 ms) marked
  inertia    every run's acceleration error against +-1 % (goal +-0.25 %), and each segment's speed over the
             measurement window
  coastdown  each 10 mph band's measured force against the target with its tolerance, and the coast itself
report.md lists every result next to its tolerance, with PASS/FAIL, and the procedure's notes.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from vvdyno_rt.config import Config, load_stored
from vvdyno_rt.telemetry.rundb import read_meta, read_samples
from vvdyno_rt.units import MPH_MPS


class VerifyReportError(Exception):
    """The database is not a complete verify run (no verify_json / segments_json, or no samples)."""


def is_verify(meta: dict) -> bool:
    return str(meta.get("mode", "")).startswith("verify-")


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _segment(s: dict[str, np.ndarray], seg: dict) -> dict[str, np.ndarray]:
    """One segment's samples, t_s from 0 at its start."""
    tick = s["tick"]
    keep = (tick >= seg["tick0"]) & (tick < seg["tick1"])
    out = {k: v[keep] for k, v in s.items()}
    out["t_s"] = out["t_s"] - float(seg["t0_s"])
    return out


def _verdict(ok: bool) -> str:
    return "PASS" if ok else "FAIL"


def load(db: str | Path) -> tuple[dict, dict, list[dict], dict[str, np.ndarray]]:
    p = Path(db)
    meta = read_meta(p)
    if not is_verify(meta):
        raise VerifyReportError(f"{p}: mode {meta.get('mode')!r} is not a verify run")
    for key in ("verify_json", "segments_json"):
        if not meta.get(key):
            raise VerifyReportError(f"{p}: meta {key} missing: the verify run did not finish (outcome "
                                    f"{meta.get('outcome', 'none')})")
    try:
        res, segs = json.loads(meta["verify_json"]), json.loads(meta["segments_json"])
    except json.JSONDecodeError as e:
        raise VerifyReportError(f"{p}: meta verify_json / segments_json is not JSON ({e})") from None
    if "error" in res:
        raise VerifyReportError(f"{p}: the verify run stopped on an error: {res['error']}")
    s = read_samples(p)
    if not len(s["t_s"]) or not segs:
        raise VerifyReportError(f"{p}: no samples or no segments recorded")
    return meta, res, segs, s


# --------------------------------------------------------------------------------------------------
def _response_figure(plt, res: dict, segs: list[dict], s: dict, path: Path) -> dict:
    results = res["results"]
    n = len(results)
    cols = 2 if n > 1 else 1
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(6.0 * cols, 3.4 * rows), squeeze=False)
    for ax, r in zip(axes.flat, results):
        seg = next((g for g in segs if g.get("rate_mph_s") == r["rate_mph_s"]), None)
        if seg is None:
            ax.set_title(f"{r['rate_mph_s']:g} mph/s {r['edge']}: no segment recorded")
            continue
        x = _segment(s, seg)
        t_ms = (x["t_s"] - r["t_step_s"]) * 1e3
        win = (t_ms >= -50) & (t_ms <= 300)
        final, band = r["t_dyno_final_nm"], r["band_nm"]
        ax.axhspan(final - band, final + band, color="tab:green", alpha=0.15, label="final ± 10 % of the step")
        ax.axhline(r["t_dyno_initial_nm"], color="0.6", lw=0.8, ls=":")
        ax.plot(t_ms[win], x["t_dyno_true_nm"][win], color="tab:blue", lw=1.2, label="T_dyno (emulator truth)")
        ax.axvline(r["settling_s"] * 1e3, color="tab:blue", lw=1.0, ls="-", label=f"settled {r['settling_s'] * 1e3:.0f} ms")
        ax.axvline(r["tolerance_s"] * 1e3, color="tab:red", lw=1.0, ls="--", label=f"limit {r['tolerance_s'] * 1e3:.0f} ms")
        ax.axvline(r["goal_s"] * 1e3, color="tab:orange", lw=1.0, ls=":", label=f"goal {r['goal_s'] * 1e3:.0f} ms")
        if r.get("slew_floor_s") is not None:
            ax.axvline(r["slew_floor_s"] * 1e3, color="0.4", lw=0.8, ls="-.", label=f"slew floor {r['slew_floor_s'] * 1e3:.0f} ms")
        ax.set_title(f"{r['rate_mph_s']:g} mph/s {r['edge']}: {_verdict(r['pass'])}", fontsize=10)
        ax.set_xlabel("time from the step [ms]")
        ax.set_ylabel("dyno torque [N m]")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="best")
    for ax in list(axes.flat)[n:]:
        ax.set_visible(False)
    fig.suptitle("§1066.245 response: the true dyno torque into ±10 % of each step", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return {"file": path.name, "title": "step responses",
            "caption": "each step in vehicle torque: the emulator's true dyno torque, the ±10 % band around its final "
                       "value (green), the settling time (blue), the 100 ms limit (red) and the 50 ms goal (orange)"}


def _inertia_figures(plt, res: dict, segs: list[dict], s: dict, out: Path, ratio: float) -> list[dict]:
    figs = []
    results = res["results"]
    fig, ax = plt.subplots(figsize=(9, 4))
    labels, tol, goal = [], None, None
    for i, r in enumerate(results):
        errs = [x["error_pct"] for x in r["runs"]]
        ax.plot([i] * len(errs), errs, "o", color="tab:blue" if r["pass"] else "tab:red", ms=5)
        labels.append(f"{r['direction']}\n{r['rate_mph_s']:g} mph/s")
        tol, goal = r["tolerance_pct"], r["goal_pct"]
    if tol is not None:
        ax.axhspan(-tol, tol, color="tab:green", alpha=0.10, label=f"±{tol:g} % (regulation)")
        ax.axhline(goal, color="tab:orange", ls=":", lw=1.0, label=f"±{goal:g} % (goal)")
        ax.axhline(-goal, color="tab:orange", ls=":", lw=1.0)
    ax.axhline(0.0, color="0.5", lw=0.6)
    ax.set_xticks(range(len(labels)), labels, fontsize=8)
    ax.set_ylabel("acceleration error [%]")
    ax.set_title("§1066.265 inertia: every run's mean acceleration vs F / M_eff", fontsize=11)
    ax.grid(alpha=0.3, axis="y")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "inertia_errors.png", dpi=110)
    plt.close(fig)
    figs.append({"file": "inertia_errors.png", "title": "inertia errors",
                 "caption": "each run's error of the emulated mean acceleration against F / M_eff, per direction and "
                            "rate, inside the ±1 % regulation band (green) and the ±0.25 % goal (orange)"})
    fig, ax = plt.subplots(figsize=(9, 4))
    for seg in segs:
        x = _segment(s, seg)
        ax.plot(x["t_s"], x["w_true_rad_s"] * ratio / MPH_MPS, lw=0.9, label=seg["label"])
    if results:
        lo, hi = sorted(results[0]["window_mph"])
        ax.axhspan(lo, hi, color="0.85", alpha=0.4, label=f"window {lo:g}-{hi:g} mph")
    ax.set_xlabel("time in the segment [s]")
    ax.set_ylabel("vehicle speed (emulator truth) [mph]")
    ax.set_title("inertia segments: speed under constant vehicle torque", fontsize=11)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=6, ncol=2)
    fig.tight_layout()
    fig.savefig(out / "inertia_speeds.png", dpi=110)
    plt.close(fig)
    figs.append({"file": "inertia_speeds.png", "title": "inertia segments",
                 "caption": "each segment's true vehicle speed; the acceleration is measured inside the shaded window"})
    return figs


def _coastdown_figures(plt, res: dict, segs: list[dict], s: dict, out: Path, ratio: float) -> list[dict]:
    results = res["results"]
    mid = [0.5 * (r["band_mph"][0] + r["band_mph"][1]) for r in results]
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(12, 4))
    tol = [r["tolerance_n"] for r in results]
    a1.bar(mid, [2 * x for x in tol], bottom=[-x for x in tol], width=6.0, color="tab:green", alpha=0.15,
           label="tolerance ±max(9 N, 1 %)")
    a1.plot(mid, [r["error_n"] for r in results], "o", color="tab:blue", label="measured - target (mean of runs)")
    for r, m in zip(results, mid):
        for f in r.get("f_meas_runs_n", []):
            a1.plot([m], [f - r["f_target_n"]], ".", color="0.5", ms=3)
    a1.axhline(0.0, color="0.5", lw=0.6)
    a1.set_ylabel("force error [N]")
    a1.set_xlabel("band centre [mph]")
    a1.set_title("§1066.270 coastdown: force error per 10 mph band", fontsize=11)
    a1.grid(alpha=0.3)
    a1.legend(fontsize=8)
    for seg in segs:
        x = _segment(s, seg)
        a2.plot(x["t_s"], x["w_true_rad_s"] * ratio / MPH_MPS, lw=0.9, label=seg["label"])
    for r in results:
        a2.axhline(r["band_mph"][1], color="0.8", lw=0.6)
    a2.set_xlabel("time in the coast [s]")
    a2.set_ylabel("vehicle speed (emulator truth) [mph]")
    a2.set_title("the coasts, with the band edges", fontsize=11)
    a2.grid(alpha=0.3)
    a2.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "coastdown.png", dpi=110)
    plt.close(fig)
    return [{"file": "coastdown.png", "title": "coastdown bands",
             "caption": "left: each band's measured mean force minus its target (blue; grey: each run), inside the "
                        "tolerance ±max(9 N, 1 %) (green); right: each coast's true speed and the band edges"}]


# --------------------------------------------------------------------------------------------------
def _rows(res: dict) -> list[str]:
    kind = res.get("kind")
    out = []
    if kind == "response":
        out.append("| step | settling | limit / goal | rise 10-90 % | overshoot | steady-state error | slew floor | verdict |")
        out.append("|---|---|---|---|---|---|---|---|")
        for r in res["results"]:
            out.append(f"| {r['rate_mph_s']:g} mph/s {r['edge']} ({r['t_dyno_step_nm']:+.1f} N m) | "
                       f"{r['settling_s'] * 1e3:.0f} ms | {r['tolerance_s'] * 1e3:.0f} / {r['goal_s'] * 1e3:.0f} ms | "
                       f"{r['rise_10_90_s'] * 1e3:.0f} ms | {r['overshoot_pct']:.1f} % | "
                       f"{r['steady_state_error_nm']:+.3f} N m | {r['slew_floor_s'] * 1e3:.0f} ms | "
                       f"{_verdict(r['pass'])}{'' if r['goal_met'] else ' (goal missed)'} |")
    elif kind == "inertia":
        out.append("| direction | rate | runs | mean error | worst error | limit / goal | verdict |")
        out.append("|---|---|---|---|---|---|---|")
        for r in res["results"]:
            out.append(f"| {r['direction']} | {r['rate_mph_s']:g} mph/s | {len(r['runs'])} | {r['mean_error_pct']:+.4f} % | "
                       f"{r['max_abs_error_pct']:.4f} % | ±{r['tolerance_pct']:g} / ±{r['goal_pct']:g} % | "
                       f"{_verdict(r['pass'])}{'' if r['goal_met'] else ' (goal missed)'} |")
    elif kind == "coastdown":
        out.append("| band | target | measured | error | tolerance | verdict |")
        out.append("|---|---|---|---|---|---|")
        for r in res["results"]:
            hi, lo = r["band_mph"]
            out.append(f"| {hi:g}-{lo:g} mph | {r['f_target_n']:.1f} N | {r['f_meas_n']:.1f} N | {r['error_n']:+.2f} N "
                       f"({r['error_pct']:+.3f} %) | ±{r['tolerance_n']:.1f} N | "
                       f"{_verdict(r['pass'])}{'' if r['goal_met'] else ' (goal missed)'} |")
    return out


def make(db: str | Path, out: str | Path) -> dict:
    """Write the procedure's figures, verify.json and report.md into `out`; returns the paths and the result."""
    meta, res, segs, s = load(db)
    plt = _plt()
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    raw = meta.get("config_yaml")  # as report: validated as strictly as a config file (ConfigError: exit 2)
    cfg = load_stored(Config, raw, f"{db}: meta config_yaml") if raw else Config()
    ratio = cfg.vehicle.ratio_m_per_rad
    kind = res.get("kind") or meta["mode"].split("-", 1)[1]
    if kind == "response":
        figs = [_response_figure(plt, res, segs, s, out_dir / "response_steps.png")]
    elif kind == "inertia":
        figs = _inertia_figures(plt, res, segs, s, out_dir, ratio)
    elif kind == "coastdown":
        figs = _coastdown_figures(plt, res, segs, s, out_dir, ratio)
    else:
        raise VerifyReportError(f"{db}: unknown verify kind {kind!r}")
    (out_dir / "verify.json").write_text(json.dumps(res, indent=2, sort_keys=True, default=float) + "\n")
    md = [f"# verify {kind}: {_verdict(res['pass'])}{'' if res.get('goal_met') else ' (goal missed)'}", "",
          f"- database: `{Path(db).name}`, version {meta.get('version', '?')}, started {meta.get('started_utc', '?')}",
          f"- procedure: {res.get('procedure', kind)}", f"- vehicle: {res.get('vehicle', cfg.vehicle.name)}",
          f"- runner: {res.get('runner', '?')}" + (f" on {res['bus']}" if res.get("bus") else ""),
          f"- segments: {len(segs)} (each taken on its own; none is joined to another)",
          *(f"- {k.replace('_', ' ')}: {v}" for k, v in res.get("tolerance", {}).items()), "", *_rows(res), ""]
    for f in figs:
        md += [f"## {f['title']}", "", f"![{f['title']}]({f['file']})", "", f["caption"], ""]
    if res.get("notes"):
        md += ["## notes", ""] + [f"- {n}" for n in res["notes"]] + [""]
    (out_dir / "report.md").write_text("\n".join(md))
    summary = {"kind": kind, "pass": res["pass"], "goal_met": res.get("goal_met"), "results": len(res["results"])}
    return {"out": str(out_dir), "figures": [f["file"] for f in figs], "metrics": summary,
            "report": str(out_dir / "report.md"), "verify": res}
