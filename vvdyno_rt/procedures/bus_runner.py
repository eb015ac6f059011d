"""Verification over the bus: each segment of a procedure runs through the real daemon (`vvdyno-rt run`) and the
plant emulator (`vvdyno-rt emulate`) as two processes on a CAN bus, in real time, instead of in one process.

Per segment: the emulator starts holding the plant at the segment's initial speed (publishing TorqueCell and
DynoStatus) with the procedure's vehicle-torque profile in place of the driver; the daemon starts with
--autostart, goes RUNNING on fresh sensors and enables the drive; the emulator's time 0 is that first enabled
DynoCommand (as the offline sim's is the controller's reset). After the segment's duration the emulator stops,
the daemon gets SIGTERM; the emulator's truth is merged into the daemon's run database on the shared
CLOCK_MONOTONIC, and the procedure measures those samples exactly as it measures the offline ones.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from vvdyno_rt.config import Config, PlantConfig, dump_yaml
from vvdyno_rt.telemetry.rundb import merge_truth, read_truth
from vvdyno_rt.runtime.procs import ProcessPair, last_json_line
from vvdyno_rt.telemetry.rundb import read_events, read_meta, read_samples
from vvdyno_rt.procedures.runner import Profile, VerifyError

IDENTIFY_TAIL_S = 1.0  # the emulator runs this much past an identify segment: the daemon has all of it RUNNING
HUB_STALE_MS = 50.0  # the loopback hub is a websocket relay: its delivery jitter reaches ms (as in demo)


class BusRunner:
    name = "bus"

    def __init__(self, interface: str, channel: str, workdir: str | Path | None = None,
                 startup_timeout_s: float = 60.0):
        self.interface, self.channel = interface, channel
        self.work = Path(workdir) if workdir else Path(tempfile.mkdtemp(prefix="vvdyno-verify-"))
        self.work.mkdir(parents=True, exist_ok=True)
        self.startup_timeout_s = startup_timeout_s
        self.n = 0
        self.segments: list[dict] = []  # per segment: the daemon's and the emulator's summaries

    def _pair(self, cfg: Config, pc: PlantConfig, v0_mps: float, duration_s: float, profile: Profile, mode: str,
              daemon_args: list[str] | None = None, files: dict[str, str] | None = None) -> tuple[Path, Path, int]:
        """One segment through the two processes: (the daemon's run database with the truth merged in, the
        emulator's truth database, the run's t0 on CLOCK_MONOTONIC [ns]). A fault while the plant ran, a process
        that failed or a run without a closed loop is a VerifyError naming the segment and where its logs are."""
        self.n += 1
        d = self.work / f"segment-{self.n:03d}"
        d.mkdir(parents=True, exist_ok=True)
        run_cfg = cfg.model_copy(deep=True)
        if self.interface == "remote":
            run_cfg.supervisor.stale_ms = max(run_cfg.supervisor.stale_ms, HUB_STALE_MS)
        (d / "config.yaml").write_text(dump_yaml(run_cfg))
        (d / "plant.yaml").write_text(dump_yaml(pc))
        for name, text in (files or {}).items():
            (d / name).write_text(text)
        extra = [str(d / a[1:]) if a.startswith("@") else a for a in daemon_args or []]  # "@name": a file in d
        common = ["-c", str(d / "config.yaml"), "--interface", self.interface, "--channel", self.channel]
        truth, db = d / "truth.sqlite", d / "run.sqlite"
        pair = ProcessPair(d, ["emulate", *common, "--plant", str(d / "plant.yaml"), "--profile", profile.to_json(),
                               "--initial-speed", repr(v0_mps), "--hold", "--duration", repr(duration_s),
                               "--truth", str(truth), "--json"],
                           ["run", *common, "--autostart", *extra, "--db", str(db), "--json"])
        with pair:  # an exception (Ctrl-C) here: the daemon first, with its safe stop, then the emulator
            ended = pair.wait(self.startup_timeout_s + duration_s)
            if pair.emulator.poll() is None:
                why = "timed out"
                if ended == "daemon":  # its own last word (a bad database path, a full disk, the bus) says why
                    why = f"the daemon exited ({pair.daemon.returncode}: {pair.last_log_line('daemon')})"
                raise VerifyError(f"over the bus, segment {self.n} ({mode}): {why} before the emulator finished; "
                                  f"logs in {d}")
            pair.stop("emulator", emulator_timeout_s=10.0, daemon_timeout_s=30.0)
        e_rc, e_out, d_rc, d_out = pair.emulator_rc, pair.emulator_out, pair.daemon_rc, pair.daemon_out
        # the daemon is stopped after the emulator: its stale-sensor fault then is expected, and a run that ends
        # in a latched fault exits 3 (runtime/lifecycle.py EXIT_FAULT); a fault while the plant ran is judged below
        if e_rc != 0 or d_rc not in (0, 3):
            raise VerifyError(f"over the bus, segment {self.n}: emulator exit {e_rc}, daemon exit {d_rc}; logs in {d}")
        d_sum, e_sum = last_json_line(d_out), last_json_line(e_out)
        self.segments.append({"daemon": {k: d_sum.get(k) for k in ("ticks", "overruns", "fault", "final_state",
                                                                   "period_jitter_p99_us")},
                              "emulator": {k: e_sum.get(k) for k in ("steps", "timeout_steps", "overruns",
                                                                     "held_publishes")}})
        t0_ns = int(read_meta(db)["t0_monotonic_ns"])
        merge_truth(db, truth, t0_ns)
        tr = read_truth(truth)
        if len(tr["t_mono_ns"]) < 2 or not len(read_samples(db)["t_s"]):
            raise VerifyError(f"over the bus, segment {self.n}: no closed loop recorded; logs in {d}")
        t_start, t_end = tr["t_mono_ns"][0] * 1e-9, tr["t_mono_ns"][-1] * 1e-9
        # a fault while the plant ran spoils the segment (the one after the emulator has stopped -- stale
        # sensor -- is expected: the daemon is stopped after the emulator)
        faults = [(t, e) for t, lv, ev, e in read_events(db) if ev == "fault" and t + t0_ns * 1e-9 < t_end - 0.001]
        self.segments[-1]["faults_during_segment"] = [e.get("fault") for _, e in faults]
        if faults:
            t, e = faults[0]
            raise VerifyError(f"over the bus, segment {self.n} ({mode}): the daemon faulted ({e.get('fault')}) "
                              f"{t + t0_ns * 1e-9 - t_start:.3f} s into the segment; logs in {d}")
        return db, truth, t0_ns

    def segment(self, cfg: Config, pc: PlantConfig, v0_mps: float, duration_s: float, profile: Profile,
                mode: str) -> dict[str, np.ndarray]:
        db, truth, t0_ns = self._pair(cfg, pc, v0_mps, duration_s, profile, mode)
        tr = read_truth(truth)
        s = read_samples(db)
        t_mono = s["t_s"] + t0_ns * 1e-9
        t_start, t_end = tr["t_mono_ns"][0] * 1e-9, tr["t_mono_ns"][-1] * 1e-9
        keep = (t_mono >= t_start) & (t_mono <= t_end)
        out = {k: v[keep] for k, v in s.items()}
        # on the plant's own clock (its steps; the profile's time): where the emulator skipped deadlines the
        # plant stood still while the daemon's wall clock went on
        out["t_s"] = np.interp(t_mono[keep], tr["t_mono_ns"] * 1e-9, tr["t_s"] - tr["t_s"][0])
        return out

    def identify_segment(self, cfg: Config, pc: PlantConfig, plan, i: int) -> dict[str, np.ndarray]:
        """Segment i of identify's plan: the daemon runs the Excitation (`run --excitation PLAN --segment i`) under
        its own supervisor, the emulator applies the segment's vehicle torque. The daemon's samples (what it
        measured and commanded) from its first RUNNING tick on, one per tick: a tick the daemon skipped (a late
        wake-up) repeats the one before it, flagged as a held cell sample, with the command the drive then applied
        (the last one for the emulated drive's command_timeout_ms, then U = 0). A fault is an IdentifyError."""
        from vvdyno_rt.procedures import identify as ident

        seg = plan.segments[i]
        try:
            db, _, _ = self._pair(cfg, pc, seg.set_speeds_rad_s[0] * cfg.vehicle.ratio_m_per_rad,
                                  seg.duration_s + IDENTIFY_TAIL_S, ident.segment_profile(seg), f"identify {seg.kind}",
                                  ["--excitation", "@plan.json", "--segment", str(i)], {"plan.json": plan.to_json()})
        except VerifyError as e:
            raise ident.IdentifyError(f"segment {seg.kind}: {e}; the excitation was stopped (safe command)") from None
        out, stats = ident.daemon_segment(read_samples(db), seg, cfg.loop.dt_s, pc.actuator.command_timeout_ms,
                                          f"segment {seg.kind} over the bus (logs in {db.parent})")
        self.segments[-1]["identify"] = stats
        self.segments[-1]["run_db"] = str(db)
        return out
