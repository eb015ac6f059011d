"""Run report: the paper's figures from a run database, the metrics (metrics.json) and a one-page report.md.

    fig08_speed.png         shaft speed vs virtual-vehicle speed (and the cycle), rpm        (paper fig. 8)
    fig09_torque.png        dyno torque vs the desired torque of eq. 5, N m                 (paper fig. 9)
    fig10_errors.png        speed error w - w_v (rpm) and torque error T_dyno - T_des (N m)  (paper fig. 10)
    fig11_effort.png        feedforward vs feedback effort (U) with the supply pressure (psi) (paper fig. 11)
    trace.png               vehicle speed vs the cycle with the +-2 mph / +-1 s drive-trace envelope
    timing.png              loop period and compute time histograms (real-time runs only)
    road_fidelity.png       emulated runs: w vs the speed the same true T_veh gives on the road
    error_spectrum.png      emulated runs: PSD of the full-band eq. 5 error (truth), each band labelled with its std
Only RUNNING samples (state 2) are used when the run has other states. matplotlib is imported here only
(`pip install 'vvdyno-rt[report]'`); the core install does not need it.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from vvdyno_rt.reports import metrics as M
from vvdyno_rt.config import Config, ConfigError, PlantConfig, load_stored, stored_document
from vvdyno_rt.flags import State
from vvdyno_rt.telemetry.rundb import read_events, read_meta, read_samples
from vvdyno_rt.units import MPH_MPS, PSI_PA, RPM_RAD_S

STATE_RUNNING = int(State.RUNNING)
TRUTH = ("w_true_rad_s", "t_veh_true_nm", "t_dyno_true_nm")
MIN_SAMPLES = 20
DT_RANGE_S = (1.0 / 20_000, 1.0 / 10)  # loop.rate_hz 10..20000
# the columns every figure and metric is made of: never infinite, not NULL on every sample
REQUIRED = ("w_rad_s", "w_v_rad_s", "t_meas_nm", "t_veh_hat_nm", "u_ff", "u_fb", "u")


class ReportError(Exception):
    """The report cannot be made (missing file, empty run, missing matplotlib)."""


@dataclass
class Run:
    path: Path
    meta: dict
    cfg: Config
    s: dict[str, np.ndarray]  # RUNNING samples only
    dt: float
    notes: list[str] = field(default_factory=list)
    n_total: int = 0
    missing_ticks: int | None = None  # ticks the daemon's schedule skipped between the first and last RUNNING one

    @property
    def emulated(self) -> bool:
        return all(c in self.s and len(self.s[c]) and np.all(np.isfinite(self.s[c])) for c in TRUTH)

    @property
    def has_cycle(self) -> bool:
        v = self.s.get("v_cycle_mps")
        return v is not None and len(v) > 0 and bool(np.all(np.isfinite(v)))

    @cached_property
    def j_shaft_true(self) -> float | None:
        """The plant's J_trans + J_dyno from meta plant_yaml (sim, verify), else None (metrics then use the rig's)."""
        py = self.meta.get("plant_yaml")
        if not py:
            return None
        try:
            return load_stored(PlantConfig, py, "meta plant_yaml").shaft.j_shaft_kgm2
        except ConfigError:  # a foreign or damaged meta: the rig's values (the report's notes say so)
            return None

    @property
    def realtime(self) -> bool:
        c = self.s.get("compute_us")
        return c is not None and bool(np.any(np.isfinite(c)))


def load_run(path: str | Path) -> Run:
    p = Path(path)
    if not p.is_file():
        raise ReportError(f"{p}: no such run database")
    try:
        meta = read_meta(p)
        s = read_samples(p)
    except Exception as e:  # sqlite3.DatabaseError and friends: not a run database
        raise ReportError(f"{p}: not a vvdyno-rt run database ({e})") from None
    notes = []
    raw = meta.get("config_yaml")
    if raw:  # validated as strictly as a config file: a damaged one is an error, not silently the defaults
        try:
            cfg = load_stored(Config, raw, f"{p}: meta config_yaml")
        except ConfigError as e:
            raise ReportError(str(e)) from None
    else:
        cfg = Config()
        notes.append("no config_yaml in the run database: embedded defaults used")
    n = len(s["t_s"])
    if n == 0:
        raise ReportError(f"{p}: the run has no samples")
    if n < MIN_SAMPLES:
        raise ReportError(f"{p}: the run has only {n} samples; a report needs at least {MIN_SAMPLES}")
    tk_all = s["tick"]
    bad = np.flatnonzero(np.diff(tk_all) <= 0)  # the rows come ordered by tick: a repeat is a duplicate
    if len(bad):
        i = int(bad[0]) + 1
        raise ReportError(f"{p}: samples row {i + 1}: tick {int(tk_all[i])} appears twice: expected one row per tick "
                          "(a damaged or merged database)")
    t_all = s["t_s"]
    fin = np.isfinite(t_all)
    back = np.flatnonzero(np.diff(t_all[fin]) <= 0)
    if len(back):
        rows = np.flatnonzero(fin)
        i = int(rows[int(back[0]) + 1])
        raise ReportError(f"{p}: samples row {i + 1} (tick {int(tk_all[i])}): t_s {float(t_all[i]):.9g} does not come "
                          "after the row before it: expected time increasing with the tick")
    states = s["state"]
    run_tk = tk_all[states == STATE_RUNNING]
    missing = (int(run_tk[-1] - run_tk[0] + 1) - int(((tk_all >= run_tk[0]) & (tk_all <= run_tk[-1])).sum())
               if len(run_tk) else None)
    if np.any(states != STATE_RUNNING):
        keep = states == STATE_RUNNING
        if keep.sum() < 20:
            raise ReportError(f"{p}: only {int(keep.sum())} RUNNING samples of {n}")
        notes.append(f"{n - int(keep.sum())} of {n} samples were not RUNNING (state != 2) and are left out")
        s = {k: v[keep] for k, v in s.items()}
    if str(meta.get("mode", "")).startswith("verify-"):
        notes.append("a verification database: its runs are concatenated segments (meta segments_json); "
                     "figures and metrics span the segment joins, use `vvdyno-rt verify --json` for the results")
    t = s["t_s"]
    if not np.all(np.isfinite(t)):
        raise ReportError(f"{p}: samples.t_s has {int(np.sum(~np.isfinite(t)))} NULL/non-finite values of {len(t)}: "
                          "expected the time in seconds on every sample")
    for c in REQUIRED:
        x = s[c]
        if np.any(np.isinf(x)):
            raise ReportError(f"{p}: samples.{c} has {int(np.sum(np.isinf(x)))} infinite values: expected finite numbers")
        if not np.any(np.isfinite(x)):
            raise ReportError(f"{p}: samples.{c} is NULL on every sample: expected a recorded value")
    if "dt_s" in meta:
        raw = meta["dt_s"]
        try:
            dt = float(raw)
        except (TypeError, ValueError):
            dt = math.nan
        if not (math.isfinite(dt) and dt > 0):
            raise ReportError(f"{p}: meta dt_s = {raw!r}: expected the loop period in seconds (a finite number > 0)")
        step = float(np.median(np.diff(t)))
        if step > 0 and not (0.1 < dt / step < 10.0):
            raise ReportError(f"{p}: meta dt_s = {raw!r} s disagrees with the sample times (median step {step:.6g} s)")
    else:
        dt = float(np.median(np.diff(t)))
        if not (math.isfinite(dt) and dt > 0):
            raise ReportError(f"{p}: no meta dt_s and the sample times give no period (median step {dt!r} s)")
    if not (DT_RANGE_S[0] <= dt <= DT_RANGE_S[1]):
        raise ReportError(f"{p}: the loop period {dt:.6g} s is outside {DT_RANGE_S[0]:g}..{DT_RANGE_S[1]:g} s "
                          "(loop.rate_hz 10..20000)")
    return Run(path=p, meta=meta, cfg=cfg, s=s, dt=dt, notes=notes, n_total=n, missing_ticks=missing)


# --------------------------------------------------------------------------------------------------
# Numbers
# --------------------------------------------------------------------------------------------------
def trace_check(run: Run, tol_mph: float = 2.0, tol_s: float = 1.0) -> dict:
    """Drive-trace excursions of the (measured) vehicle speed beyond +-tol_mph within +-tol_s of the cycle."""
    if not run.has_cycle:
        return {"available": False, "reason": "no cycle speed recorded (v_cycle_mps is NULL)",
                "tol_mph": tol_mph, "tol_s": tol_s, "count": None, "excursions": []}
    s = run.s
    t = s["t_s"]
    v = s["w_rad_s"] * run.cfg.vehicle.ratio_m_per_rad
    exc = M.excursions(t, v, t, s["v_cycle_mps"], tol_mph, tol_s)
    return {"available": True, "tol_mph": tol_mph, "tol_s": tol_s, "count": len(exc),
            "time_outside_s": float(sum(e["end_s"] - e["start_s"] for e in exc)),
            "max_beyond_mph": float(max((e["max_beyond_mph"] for e in exc), default=0.0)), "excursions": exc}


def plant_road_fidelity(run: Run) -> dict | None:
    """Road fidelity on the plant's own clock over the RUNNING window (vvdyno_rt/reports/fidelity.py), when the run
    database holds the emulator's steps (a demo); None otherwise. Cached on the run."""
    if "_rf" in run.__dict__:
        return run.__dict__["_rf"]
    from vvdyno_rt.reports.fidelity import road_fidelity
    from vvdyno_rt.telemetry.rundb import read_plant_truth

    rf = None
    try:
        got = read_plant_truth(run.path)
    except Exception:  # noqa: BLE001 - an older database without the table
        got = None
    t0 = run.meta.get("t0_monotonic_ns")
    if got is not None and t0 is not None and len(run.s["t_s"]):
        truth, dt = got
        t0n = int(t0)
        rf = road_fidelity(run.cfg, truth, dt, t0n + float(run.s["t_s"][0]) * 1e9, t0n + float(run.s["t_s"][-1]) * 1e9)
        if rf.get("road_fidelity_rms_rpm") is None:
            rf = None
        else:
            rf["t_run_s"] = (rf["t_mono_ns"] - t0n) * 1e-9  # the daemon's clock, for the time axis
    run.__dict__["_rf"] = rf
    return rf


def cycle_name(run: Run) -> str:
    """The cycle as driven: meta cycle (the demo and sim write it), else the plant config's driver."""
    c = run.meta.get("cycle")
    if c:
        return str(c)
    py = run.meta.get("plant_yaml")
    if py:
        try:
            d = stored_document(py, "meta plant_yaml").get("driver") or {}
            if isinstance(d, dict) and d.get("cycle"):
                return f"{str(d['cycle']).upper()} × {d.get('speed_scale', 1):g}"
        except ConfigError:
            pass
    return "not recorded"


def first_fault(run: Run) -> tuple[str, int, float] | None:
    for t, _lv, name, d in _events(run.path):
        if name == "fault":
            return str(d.get("fault")), int(d.get("code", 0)), float(t)
    return None


def compute_metrics(run: Run) -> dict:
    m = M.compute(run.cfg, run.s, run.dt, j_shaft_true=run.j_shaft_true)
    m.update(M.timing(run.s) if run.realtime else {})
    if run.realtime:
        per = run.s["period_us"]
        per = per[np.isfinite(per)]
        nominal = run.dt * 1e6
        m["period_overrun_fraction"] = float(np.mean(per > 1.5 * nominal)) if len(per) else None
        m["missing_ticks"] = run.missing_ticks  # skipped by the schedule inside the RUNNING window (no row at all)
    rf = plant_road_fidelity(run)
    if rf is not None:
        m["road_fidelity_rms_rpm"], m["road_fidelity_max_rpm"] = rf["road_fidelity_rms_rpm"], rf["road_fidelity_max_rpm"]
        m["road_fidelity_clock"] = "plant"
        m["plant_steps_in_window"] = rf["plant_steps"]
        m["plant_steps_missing"] = rf["plant_steps_missing"]
    elif m.get("road_fidelity_rms_rpm") is not None:
        m["road_fidelity_clock"] = ("daemon ticks (no plant clock stored; each row counted as one period, "
                                    f"{m.get('missing_ticks') or 0} missing ticks)") if run.realtime else "plant (offline: one tick = one plant step)"
    m["trace"] = trace_check(run)
    m["mode"] = run.meta.get("mode")
    m["cycle"] = cycle_name(run)
    m["outcome"] = run.meta.get("outcome")
    f = first_fault(run)
    if f is not None:
        m["fault"], m["fault_code"], m["fault_t_s"] = f
    m["samples_total"] = run.n_total
    m["samples_running"] = int(len(run.s["t_s"]))
    m["duration_s"] = float(run.s["t_s"][-1] - run.s["t_s"][0]) if len(run.s["t_s"]) else 0.0
    return _clean(m)


_clean = M.json_safe


# --------------------------------------------------------------------------------------------------
# Figures
# --------------------------------------------------------------------------------------------------
def _plt():
    try:
        import matplotlib
    except ImportError:
        raise ReportError("the report needs matplotlib, which is not installed: pip install 'vvdyno-rt[report]' "
                          "(or pip install matplotlib)") from None
    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    plt.rcParams.update({"figure.dpi": 110, "savefig.dpi": 110, "axes.grid": True, "grid.alpha": 0.35,
                         "axes.titlesize": 12, "axes.labelsize": 11, "legend.fontsize": 9, "legend.framealpha": 0.85,
                         "axes.titleweight": "bold"})
    return plt


def _dec(t: np.ndarray, *ys: np.ndarray, n_max: int = 6000):
    """Min/max-envelope decimation for plotting long runs (keeps the peaks); returns (t, y1, y2, ...)."""
    n = len(t)
    if n <= n_max:
        return (t, *ys)
    k = int(math.ceil(n / (n_max / 2)))
    m = n // k
    tt = t[: m * k].reshape(m, k)
    out_t = np.repeat(tt[:, 0], 2)
    out = [out_t]
    for y in ys:
        yy = y[: m * k].reshape(m, k)
        lo, hi = np.nanmin(yy, axis=1), np.nanmax(yy, axis=1)
        # order each pair in time so the line does not zig-zag backwards
        first_is_min = np.nanargmin(yy, axis=1) <= np.nanargmax(yy, axis=1)
        pair = np.where(first_is_min[:, None], np.stack([lo, hi], 1), np.stack([hi, lo], 1))
        out.append(pair.reshape(-1))
    return tuple(out)


def _movmean(x: np.ndarray, n: int) -> np.ndarray:
    if n <= 1 or len(x) < n:
        return x
    c = np.cumsum(np.insert(np.nan_to_num(x), 0, 0.0))
    y = (c[n:] - c[:-n]) / n
    pad = n // 2
    return np.concatenate([np.full(pad, y[0]), y, np.full(len(x) - len(y) - pad, y[-1])])


def _num(m: dict, key: str) -> float:
    """A metric for a figure title: nan when missing or None (a metric over no finite samples)."""
    v = m.get(key)
    return math.nan if v is None else v


_MARKS: list[tuple[float, str, str]] = []  # (t on the figures' time axis, kind, label) of the run being drawn
_ON_SAVE: list = []  # make(progress=...): called with each figure's file name as it is written


def _event_marks(run: Run, t_zero: float) -> list[tuple[float, str, str]]:
    """Fault and state-change events on the figures' time axis (seconds from the first RUNNING sample)."""
    out = []
    for t, _lv, name, d in _events(run.path):
        if name == "fault":
            out.append((t - t_zero, "fault", f"FAULT {d.get('fault')}"))
        elif name == "state":
            out.append((t - t_zero, "state", f"{d.get('from')}→{d.get('to')}"))
    return out


def _mark(ax, t_lo: float, t_hi: float) -> None:
    """Vertical lines at the faults (red, labelled) and state changes (grey dotted) inside [t_lo, t_hi]."""
    labelled = False
    for t, kind, label in _MARKS:
        if not (t_lo <= t <= t_hi):
            continue
        if kind == "fault":
            ax.axvline(t, color="red", lw=1.4, ls="-", alpha=0.9, zorder=5)
            ax.annotate(label, (t, 1.0), xycoords=("data", "axes fraction"), xytext=(3, -12),
                        textcoords="offset points", color="red", fontsize=8)
        else:
            ax.axvline(t, color="0.35", lw=0.8, ls=":", alpha=0.8, zorder=4,
                       label=None if labelled else "state change (event)")
            labelled = True


def _save(fig, path: Path, time_axes: bool = True) -> None:
    if time_axes and _MARKS:
        for ax in fig.axes:
            lo, hi = ax.get_xlim()
            _mark(ax, lo, hi)
    fig.tight_layout()
    fig.savefig(path)
    import matplotlib.pyplot as plt

    plt.close(fig)
    for cb in _ON_SAVE:
        cb(path.name)


@dataclass
class _Figs:
    """What every figure of a run report reads: the run, the metrics, the signals in plotting units, and the
    eq. 5 torque pair (desired and the dyno's, from the measured signals, low-passed) with the filter's edges."""

    run: Run
    out: Path
    m: dict
    plt: object
    cfg: object
    s: dict
    t: np.ndarray
    w: np.ndarray
    w_v: np.ndarray
    rpm: float
    ratio: float
    title_run: str
    fc: float
    fs: float
    t_des: np.ndarray
    t_dyno: np.ndarray
    edge: np.ndarray
    te: np.ndarray


def _fig_speed(c: _Figs) -> dict:
    """Speed tracking (paper fig. 8)."""
    run, out, plt, s, t = c.run, c.out, c.plt, c.s, c.t
    w, w_v, rpm, ratio, title_run = c.w, c.w_v, c.rpm, c.ratio, c.title_run
    fig, ax = plt.subplots(figsize=(11, 5))
    if run.has_cycle:
        tt, yc = _dec(t, s["v_cycle_mps"] / ratio * rpm)
        ax.plot(tt, yc, color="0.6", lw=1.0, ls="--", label="cycle speed (scaled trace)")
    tt, y1, y2 = _dec(t, w * rpm, w_v * rpm)
    ax.plot(tt, y1, color="C0", lw=1.4, label="shaft speed w (measured)")
    ax.plot(tt, y2, color="C1", lw=1.0, ls=(0, (4, 2)), label="virtual-vehicle speed w_v")
    ax.set(xlabel="time [s]", ylabel="speed [rpm]", title=f"Speed tracking (paper fig. 8) - {title_run}")
    ax.legend(loc="best")
    _save(fig, out / "fig08_speed.png")
    return {"file": "fig08_speed.png", "title": "Speed tracking (fig. 8)",
            "caption": "Shaft speed w and the virtual vehicle's speed w_v (rpm, at the dyno shaft) over time; "
                       "the lines should lie on top of each other (the cycle speed is dashed grey)."}


def _fig_torque(c: _Figs) -> dict:
    """Dyno torque vs desired torque, eq. 5 (paper fig. 9)."""
    run, out, plt, s, fc = c.run, c.out, c.plt, c.s, c.fc
    fs, t_des, t_dyno, edge, te = c.fs, c.t_des, c.t_dyno, c.edge, c.te
    fig, ax = plt.subplots(figsize=(11, 5))
    tt, a1, a2 = _dec(te, t_des[edge], t_dyno[edge])
    ax.plot(tt, a1, color="C3", lw=1.6, label="desired T_des (eq. 5, from the measured speed)")
    ax.plot(tt, a2, color="C0", lw=1.0, label="dyno torque J_dyno dw/dt - T_meas")
    if run.emulated:
        tt, a3 = _dec(te, M._lowpass(s["t_dyno_true_nm"], fc, fs)[edge])
        ax.plot(tt, a3, color="C2", lw=0.8, ls=":", label="dyno torque (emulator truth)")
    ax.set(xlabel="time [s]", ylabel="torque [N m] (negative = absorbing)", title="Dyno torque vs desired torque (paper fig. 9)")
    ax.legend(loc="best")
    _save(fig, out / "fig09_torque.png")
    return {"file": "fig09_torque.png", "title": "Dyno torque vs desired torque (fig. 9)",
            "caption": f"The torque the dyno applies (from the torque cell) against the torque the road would "
                       f"apply per eq. 5 for the measured motion; both low-passed at {fc:g} Hz (zero phase; the filter's "
                       "edges, first 1 s and last 0.25 s, are not drawn). Negative = absorbing."}


def _fig_errors(c: _Figs) -> dict:
    """Speed and torque errors (paper fig. 10)."""
    out, m, plt, t, w = c.out, c.m, c.plt, c.t, c.w
    w_v, rpm, t_des, t_dyno, edge, te = c.w_v, c.rpm, c.t_des, c.t_dyno, c.edge, c.te
    fig, (a, b) = plt.subplots(2, 1, figsize=(11, 6.5), sharex=True)
    tt, e1 = _dec(t, (w - w_v) * rpm)
    a.plot(tt, e1, color="C0", lw=0.8)
    a.set(ylabel="w - w_v [rpm]", title=f"Speed error (RMS {_num(m, 'speed_track_rms_rpm'):.2f} rpm, "
                                         f"max {_num(m, 'speed_track_max_rpm'):.1f} rpm)")
    e_tq = (t_dyno - t_des)[edge]
    tt, e2 = _dec(te, e_tq)
    b.plot(tt, e2, color="C3", lw=0.8)
    b.axhspan(-2.0, 2.0, color="C2", alpha=0.15, label="±2 N m (paper: 2 N m std)")
    b.set(xlabel="time [s]", ylabel="T_dyno - T_des [N m]",
          title=f"Torque error (std {_num(m, 'torque_err_meas_lowpass_std_nm'):.2f} N m; max "
                f"{np.max(np.abs(e_tq)) if len(e_tq) else math.nan:.1f} N m away from the filter edges)")
    b.legend(loc="best")
    fig.suptitle("Tracking errors (paper fig. 10)", fontweight="bold")
    _save(fig, out / "fig10_errors.png")
    return {"file": "fig10_errors.png", "title": "Errors (fig. 10)",
            "caption": "Top: speed tracking error w - w_v (rpm). Bottom: torque fidelity T_dyno - T_des (N m), "
                       "the shaded band is the paper's 2 N m std."}


def _fig_spectrum(c: _Figs) -> dict | None:
    """The error's spectrum (emulator truth, no filter): where the full-band error lives; None on a real rig."""
    run, out, m, plt, cfg, s, t = c.run, c.out, c.m, c.plt, c.cfg, c.s, c.t
    if run.emulated:
        e_true = M.torque_error_true(cfg, s, run.dt, run.j_shaft_true)[min(int(1.0 / run.dt), len(t) // 2):]
        f, pxx = M.error_psd(e_true, run.dt)
        fig, ax = plt.subplots(figsize=(11, 5))
        ax.loglog(f[1:], pxx[1:], color="C3", lw=1.0, label="eq. 5 error from the truth (Welch, Hann, 4096 samples)")
        bands = m.get("torque_err_true_bands_nm") or {}
        fs_ = 1.0 / run.dt
        for i, ((lo, hi), (name, val)) in enumerate(zip(M.BANDS_HZ, bands.items())):
            hi_ = fs_ / 2 if math.isinf(hi) else hi
            ax.axvspan(max(lo, f[1]), hi_, color=f"C{i}", alpha=0.08)
            ax.text(math.sqrt(max(lo, f[1]) * hi_), 0.9, f"{name.replace('_hz', ' Hz')}\n{_num(bands, name):.2f} N m",
                    transform=ax.get_xaxis_transform(), ha="center", va="top", fontsize=9)
        ax.axvline(cfg.metrics.derivative_cutoff_hz, color="0.4", ls="--", lw=1.0,
                   label=f"{cfg.metrics.derivative_cutoff_hz:g} Hz: the paper-method metric's low-pass")
        ax.set(xlabel="frequency [Hz]", ylabel="PSD [N² m² / Hz]",
               title=f"Torque error spectrum (full band std {_num(m, 'torque_err_true_fullband_std_nm'):.2f} N m, "
                     f"mean {_num(m, 'torque_err_true_mean_nm'):+.3f} N m; dyno torque noise "
                     f"{_num(m, 'dyno_torque_noise_nm'):.3f} N m above 10 Hz)")
        ax.legend(loc="lower left")
        _save(fig, out / "error_spectrum.png")
        return {"file": "error_spectrum.png", "title": "Torque error spectrum",
                "caption": "PSD of the eq. 5 error from the emulator's truth, J_veh dw/dt + T_drag(w) - T_veh, with no "
                           f"filter, at the {m.get('torque_err_true_at') or 'vehicle side (rigid shaft)'} (a compliant "
                           "shaft: T_dyno + (J_veh - J_shaft) dw_dyno/dt + T_drag(w_dyno), metrics.py); each shaded "
                           "band is labelled with its std (one-segment periodogram: the bands add up in quadrature "
                           "to the full band). The paper's method sees only what lies left of the dashed line."}
    return None


def _fig_effort(c: _Figs) -> dict:
    """Feedforward vs feedback effort and the supply pressure (paper fig. 11)."""
    run, out, m, plt, s, t = c.run, c.out, c.m, c.plt, c.s, c.t
    fig, (a, b) = plt.subplots(2, 1, figsize=(11, 6.5), sharex=True, gridspec_kw={"height_ratios": [2, 1]})
    nwin = max(1, int(round(0.05 / run.dt)))
    uff_m, ufb_m = _movmean(s["u_ff"], nwin), _movmean(s["u_fb"], nwin)
    tt, u2, u3 = _dec(t, s["u_ff"], s["u_fb"])
    a.plot(tt, u2, color="C0", lw=0.6, alpha=0.25)
    a.plot(tt, u3, color="C3", lw=0.6, alpha=0.25)
    tt, u2m, u3m = _dec(t, uff_m, ufb_m, n_max=3000)
    a.plot(tt, u2m, color="C0", lw=1.4, label=f"U_ff feedforward (RMS {_num(m, 'u_ff_rms'):.3f})")
    a.plot(tt, u3m, color="C3", lw=1.4, label=f"U_fb feedback (RMS {_num(m, 'u_fb_rms'):.3f})")
    a.set(ylabel="displacement command U [-]",
          title="Feedforward vs feedback effort (paper fig. 11): 50 ms means, raw samples light")
    a.legend(loc="best", ncol=2)
    tt, p = _dec(t, s["dp_pa"] / PSI_PA)
    b.plot(tt, p, color="C4", lw=1.0)
    b.set(xlabel="time [s]", ylabel="ΔP [psi]", title="Supply pressure (measured)")
    _save(fig, out / "fig11_effort.png")
    return {"file": "fig11_effort.png", "title": "Effort and pressure (fig. 11)",
            "caption": "The displacement command U split into feedforward and feedback (50 ms means over the raw "
                       "samples; a good model leaves the feedback small), and the measured supply pressure ΔP in psi."}


def _fig_trace(c: _Figs) -> dict:
    """The drive trace against the cycle with its tolerance band."""
    run, out, m, plt, s, t, w, ratio = c.run, c.out, c.m, c.plt, c.s, c.t, c.w, c.ratio
    tr = m.get("trace", {})
    if run.has_cycle:
        fig, ax = plt.subplots(figsize=(11, 5))
        vc = s["v_cycle_mps"] / MPH_MPS
        from scipy.ndimage import maximum_filter1d, minimum_filter1d

        n = max(1, int(round(tr.get("tol_s", 1.0) / max(run.dt, 1e-9))))
        hi = maximum_filter1d(vc, 2 * n + 1, mode="nearest") + tr.get("tol_mph", 2.0)
        lo = minimum_filter1d(vc, 2 * n + 1, mode="nearest") - tr.get("tol_mph", 2.0)
        tt, h, l_, v, c = _dec(t, hi, lo, w * ratio / MPH_MPS, vc)
        ax.fill_between(tt, l_, h, color="C2", alpha=0.18, lw=0, label="±2 mph within ±1 s of the cycle")
        ax.plot(tt, c, color="0.4", lw=0.9, ls="--", label="cycle (scaled)")
        ax.plot(tt, v, color="C0", lw=1.1, label="vehicle speed (shaft x R_w/R_diff)")
        t0 = s["t_s"][0]
        for i, e in enumerate(tr.get("excursions", [])[:200]):
            ax.axvspan(e["start_s"] - t0, e["end_s"] - t0 + run.dt, color="C3", alpha=0.22, lw=0,
                       label="excursion" if i == 0 else None)
        ax.set(xlabel="time [s]", ylabel="speed [mph]",
               title=f"Drive trace: {tr.get('count', 0)} excursion(s) beyond ±{tr.get('tol_mph', 2):g} mph / ±{tr.get('tol_s', 1):g} s")
        ax.legend(loc="best")
        _save(fig, out / "trace.png")
        return {"file": "trace.png", "title": "Drive trace",
                "caption": "Vehicle speed against the scaled cycle in mph with the usual tolerance band (±2 mph "
                           "within ±1 s); excursions are shaded red."}
    else:
        return {"file": None, "title": "Drive trace", "caption": "skipped: no cycle speed recorded in this run."}


def _fig_timing(c: _Figs) -> dict:
    """Loop period and compute time histograms (real-time runs)."""
    run, out, plt, s = c.run, c.out, c.plt, c.s
    if run.realtime:
        per = s["period_us"][np.isfinite(s["period_us"])]
        cmp_ = s["compute_us"][np.isfinite(s["compute_us"])]
        fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4.5))
        nominal = run.dt * 1e6
        a.hist(per, bins=120, color="C0", log=True)
        a.axvline(nominal, color="C3", ls="--", lw=1, label=f"nominal {nominal:.0f} µs")
        a.set(xlabel="loop period [µs]", ylabel="ticks (log)",
              title=f"Loop period: p50 {np.percentile(per, 50):.0f}, p99 {np.percentile(per, 99):.0f}, max {per.max():.0f} µs")
        a.legend()
        b.hist(cmp_, bins=120, color="C1", log=True)
        b.axvline(nominal, color="C3", ls="--", lw=1, label="period budget")
        b.set(xlabel="compute time per tick [µs]", ylabel="ticks (log)",
              title=f"Compute: p50 {np.percentile(cmp_, 50):.0f}, p99 {np.percentile(cmp_, 99):.0f} µs")
        b.legend()
        _save(fig, out / "timing.png", time_axes=False)  # histograms: no time axis
        return {"file": "timing.png", "title": "Loop timing",
                "caption": "Histograms (log counts) of the measured loop period and of the compute time per "
                           "tick; the dashed line is the nominal period."}
    else:
        return {"file": None, "title": "Loop timing",
                "caption": "skipped: an offline (sim) run has no wall-clock timing (compute_us is NULL)."}


def _fig_road(c: _Figs) -> dict:
    """Road fidelity: the dyno against the road for the same true vehicle torque (emulated runs)."""
    run, out, m, plt, cfg, s, t, rpm = c.run, c.out, c.m, c.plt, c.cfg, c.s, c.t, c.rpm
    rf = plant_road_fidelity(run)
    if run.emulated:
        w_true = s["w_true_rad_s"]
        if rf is not None:  # the plant's own steps (a demo): the same numbers as metrics.json and the demo's table
            tp = rf["t_run_s"] - s["t_s"][0]
            e_road = rf["e_road_rpm"] / rpm
            w_true_p = np.interp(rf["t_run_s"], s["t_s"], w_true)  # for the upper panel only
            w_true, w_road, t_rf = w_true_p, w_true_p - e_road, tp
            clock = (f"on the plant's clock: {rf['plant_steps']} plant steps; the daemon missed "
                     f"{m.get('missing_ticks') or 0} ticks")
        else:
            # the metric's own definition: one row = one period (exact offline; see road_fidelity_clock)
            w_road = M.road_speed(cfg, s["t_veh_true_nm"], float(w_true[0]), run.dt)
            t_rf = t
            clock = "one sample = one period" + (f"; {m.get('missing_ticks') or 0} missing ticks" if run.realtime else "")
        fig, (a, b) = plt.subplots(2, 1, figsize=(11, 6.5), sharex=True, gridspec_kw={"height_ratios": [2, 1]})
        tt, r1, r2 = _dec(t_rf, w_true * rpm, w_road * rpm)
        a.plot(tt, r2, color="C3", lw=2.2, alpha=0.8, label="on the road: same true T_veh, J_veh and road load")
        a.plot(tt, r1, color="C0", lw=1.0, ls=(0, (4, 2)), label="on the dyno: true shaft speed")
        a.set(ylabel="speed [rpm]", title="Road fidelity: dyno vs road for the same vehicle torque")
        a.legend(loc="best")
        tt, d = _dec(t_rf, (w_true - w_road) * rpm)
        b.plot(tt, d, color="C0", lw=0.8)
        b.axvspan(t_rf[0], t_rf[0] + 1.0, color="0.85", lw=0, label="start-up, left out of RMS / max (1 s)")
        b.set(xlabel="time [s]", ylabel="dyno - road [rpm]",
              title=f"Difference (RMS {_num(m, 'road_fidelity_rms_rpm'):.2f} rpm, max {_num(m, 'road_fidelity_max_rpm'):.2f} rpm; {clock})")
        b.legend(loc="best", fontsize=8)
        _save(fig, out / "road_fidelity.png")
        return {"file": "road_fidelity.png", "title": "Road fidelity",
                "caption": "The emulator's true shaft speed against the speed the same true vehicle-torque history "
                           "gives on the road (eq. 4 integrated); the lower panel is the difference in rpm."}
    else:
        return {"file": None, "title": "Road fidelity",
                "caption": "skipped: no emulator truth in this run (a real rig)."}


def figures(run: Run, out: Path, m: dict) -> list[dict]:
    """Write the PNGs; returns [{file, title, caption}] in report order (skipped ones with a note)."""
    plt = _plt()
    cfg, s = run.cfg, run.s
    t = s["t_s"] - s["t_s"][0]
    w, w_v = s["w_rad_s"], s["w_v_rad_s"]
    rpm = 1.0 / RPM_RAD_S
    ratio = cfg.vehicle.ratio_m_per_rad
    title_run = f"{run.path.name} ({run.meta.get('mode', '?')}, {cfg.vehicle.name})"
    _MARKS[:] = _event_marks(run, float(s["t_s"][0]))
    fc, fs = cfg.metrics.derivative_cutoff_hz, 1.0 / run.dt
    t_des, dw = M.torque_desired(cfg, w, run.dt)
    sens = cfg.controller.sensors
    t_meas = s["t_meas_nm"] * sens.torque_sign - sens.torque_offset_nm
    t_dyno = cfg.rig.j_dyno_kgm2 * dw - M._lowpass(t_meas, fc, fs)
    # the zero-phase filter's edges (first 1 s as in metrics.compute, last 0.25 s) are not drawn
    edge = np.ones(len(t), dtype=bool)
    edge[: min(int(1.0 / run.dt), len(t) // 2)] = False
    edge[max(len(t) - int(0.25 / run.dt), len(t) // 2):] = False
    te = t[edge]
    c = _Figs(run, out, m, plt, cfg, s, t, w, w_v, rpm, ratio, title_run, fc, fs, t_des, t_dyno, edge, te)
    figs = [f(c) for f in (_fig_speed, _fig_torque, _fig_errors, _fig_spectrum, _fig_effort, _fig_trace,
                           _fig_timing, _fig_road)]
    return [f for f in figs if f is not None]


# --------------------------------------------------------------------------------------------------
# The report
# --------------------------------------------------------------------------------------------------
def identity_line(meta: dict) -> str:
    """"Test **T-17**, operator **alice**, vehicle **VIN…**" from the run's meta (run --test-id / --operator /
    --vehicle-id), or "" when none was given."""
    given = [f"{label} **{meta[key]}**" for label, key in (("test", "test_id"), ("operator", "operator"),
                                                          ("vehicle", "vehicle_id")) if meta.get(key)]
    text = ", ".join(given)
    return text[:1].upper() + text[1:]


def default_out(db: str | Path) -> Path:
    p = Path(db)
    return p.parent / f"{p.stem}-report"


def make(db: str | Path, out: str | Path | None = None, progress=None) -> dict:
    """Write figures, metrics.json and report.md into `out` (default <db dir>/<stem>-report/). A verify run
    database gets the procedure's own report (verify_report: each segment on its own, against its tolerance)."""
    from vvdyno_rt.reports import verify_report

    try:
        meta = read_meta(db)
    except Exception:  # noqa: BLE001 - load_run below says what is wrong with the file
        meta = {}
    if verify_report.is_verify(meta):
        try:
            return verify_report.make(db, Path(out) if out else default_out(db))
        except verify_report.VerifyReportError as e:
            raise ReportError(str(e)) from None
    run = load_run(db)
    _plt()  # fail early and clearly without matplotlib
    out_dir = Path(out) if out else default_out(db)
    out_dir.mkdir(parents=True, exist_ok=True)
    m = compute_metrics(run)
    _ON_SAVE[:] = [progress] if progress is not None else []
    try:
        figs = figures(run, out_dir, m)
    finally:
        _ON_SAVE.clear()
    m["notes"] = run.notes + [f"{f['title']}: {f['caption']}" for f in figs if f["file"] is None]
    (out_dir / "metrics.json").write_text(json.dumps(m, indent=2, sort_keys=True) + "\n")
    (out_dir / "report.md").write_text(_markdown(run, m, figs))
    return {"out": str(out_dir), "figures": [f["file"] for f in figs if f["file"]], "metrics": m,
            "report": str(out_dir / "report.md")}


def _fmt(v, unit: str = "", nd: int = 3) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    if isinstance(v, float):
        return f"{v:.{nd}g}{(' ' + unit) if unit else ''}"
    return f"{v}{(' ' + unit) if unit else ''}"


def _markdown(run: Run, m: dict, figs: list[dict]) -> str:
    meta, cfg = run.meta, run.cfg
    tr = m.get("trace", {})
    rows = [
        ("speed tracking w - w_v, RMS / max", f"{_fmt(m.get('speed_track_rms_rpm'), 'rpm')} / {_fmt(m.get('speed_track_max_rpm'), 'rpm')}", ""),
        ("torque error vs eq. 5 from the emulator's truth, full band (no filter), std / max",
         f"{_fmt(m.get('torque_err_true_fullband_std_nm'), 'N m')} / {_fmt(m.get('torque_err_true_fullband_max_nm'), 'N m')}",
         f"truth, 0-500 Hz, at the {m.get('torque_err_true_at') or 'vehicle side (rigid shaft)'}"),
        ("  ... by band (std)", ", ".join(f"{k.replace('_hz', ' Hz')}: {_fmt(v, 'N m')}" for k, v in
                                   (m.get("torque_err_true_bands_nm") or {}).items()) or "n/a", "truth, periodogram"),
        ("  ... mean (an offset the std hides)", _fmt(m.get("torque_err_true_mean_nm"), "N m"), "truth"),
        ("dyno torque noise (std of the true dyno torque above 10 Hz)", _fmt(m.get("dyno_torque_noise_nm"), "N m"), "truth, 10-500 Hz"),
        ("torque error T_dyno - T_des (eq. 5, paper's method), std / max",
         f"{_fmt(m.get('torque_err_meas_lowpass_std_nm'), 'N m')} / {_fmt(m.get('torque_err_meas_lowpass_max_nm'), 'N m')}",
         f"measured, through a {m.get('torque_err_lowpass_hz', 10):g} Hz zero-phase low-pass; paper: 2 N m std"),
        ("torque error vs the emulator's true T_dyno through the same low-pass, std", _fmt(m.get("torque_err_true_lowpass_std_nm"), "N m"),
         f"truth dyno torque, measured speed, {m.get('torque_err_lowpass_hz', 10):g} Hz low-pass"),
        ("road fidelity (dyno vs road speed), RMS / max", f"{_fmt(m.get('road_fidelity_rms_rpm'), 'rpm')} / {_fmt(m.get('road_fidelity_max_rpm'), 'rpm')}",
         f"clock: {m.get('road_fidelity_clock') or 'n/a'}"),
        ("driver error vs the cycle, std", _fmt(m.get("driver_err_std_rpm"), "rpm"), "paper: 17 rpm std"),
        ("drive-trace excursions (±2 mph within ±1 s)",
         ((f"{tr.get('count')} ({_fmt(tr.get('time_outside_s'), 's')} outside, worst {_fmt(tr.get('max_beyond_mph'), 'mph')} beyond)"
           if tr.get("count") else "0") if tr.get("available") else "n/a (no cycle recorded)"), "listed below"),
        ("effort RMS U_ff / U_fb", f"{_fmt(m.get('u_ff_rms'))} / {_fmt(m.get('u_fb_rms'))}", ""),
        ("U saturated", _fmt(100 * m["u_saturated_fraction"] if m.get("u_saturated_fraction") is not None else None, "% of ticks"), ""),
    ]
    if run.realtime:
        rows += [
            ("loop period p50 / p99 / max", f"{_fmt(m.get('period_p50_us'), 'µs', 4)} / {_fmt(m.get('period_p99_us'), 'µs', 4)} / {_fmt(m.get('period_max_us'), 'µs', 4)}", f"nominal {run.dt * 1e6:.0f} µs"),
            ("compute time p50 / p99", f"{_fmt(m.get('compute_p50_us'), 'µs', 4)} / {_fmt(m.get('compute_p99_us'), 'µs', 4)}", ""),
            ("missing ticks", _fmt(m.get("missing_ticks")), ""),
        ]
    L = [f"# Run report: {run.path.name}", ""]
    ident = identity_line(meta)
    if ident:
        L += [ident, ""]
    f = first_fault(run)
    if f is not None:
        L.append(f"**Outcome: FAULT {f[0]} (code {f[1]}) at t = {f[2]:.3f} s** — the run's controlled part ended there; "
                 f"the metrics and figures cover the RUNNING samples before it (the red line on each time plot). "
                 f"Recorded outcome: {meta.get('outcome', '?')}.")
    else:
        L.append(f"**Outcome: {meta.get('outcome', 'not recorded')}**, no fault.")
    L.append("")
    L.append(f"mode **{meta.get('mode', '?')}**, cycle **{m.get('cycle') or 'not recorded'}**, vehicle **{cfg.vehicle.name}** "
             f"(J_veh {cfg.vehicle.j_veh_kgm2:.2f} kg m², J_shaft/J_veh {100 * cfg.rig.j_shaft_kgm2 / cfg.vehicle.j_veh_kgm2:.1f} %), "
             f"feedback {cfg.controller.feedback.structure}, {1 / run.dt:.0f} Hz; "
             f"{m['samples_running']} RUNNING samples of {m['samples_total']} ({m['duration_s']:.1f} s); "
             f"started {meta.get('started_utc', '?')}, version {meta.get('version', '?')}, outcome {meta.get('outcome', '?')}.")
    L += ["", "| metric | value | reference |", "|---|---|---|"]
    L += [f"| {a} | {b} | {c} |" for a, b, c in rows]
    L.append("")
    if tr.get("available") and tr.get("count"):
        ex = tr["excursions"]
        L.append("Drive-trace excursions: " + ", ".join(
            f"{e['start_s']:.1f}-{e['end_s']:.1f} s (+{e['max_beyond_mph']:.2f} mph)" for e in ex[:20])
            + (f", ... ({len(ex) - 20} more in metrics.json)" if len(ex) > 20 else "") + ".")
        L.append("")
    for n in run.notes:
        L.append(f"> note: {n}")
    if run.notes:
        L.append("")
    for f in figs:
        L.append(f"## {f['title']}")
        L.append("")
        if f["file"]:
            L.append(f"![{f['title']}]({f['file']})")
            L.append("")
        L.append(f["caption"])
        L.append("")
    ev = [e for e in _events(run.path) if e[1] in ("warning", "error")]
    if ev:
        L.append("## Warnings and errors logged")
        L.append("")
        for t, lv, name, d in ev[:30]:
            L.append(f"- {t:.3f} s {lv} {name} {json.dumps(d, sort_keys=True)[:200]}")
        L.append("")
    L.append("Numbers: metrics.json (metrics.compute over the RUNNING samples, loop timing, drive-trace excursions).")
    return "\n".join(L) + "\n"


def _events(path: Path) -> list:
    try:
        return read_events(path)
    except Exception:
        return []
