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
import time
from pathlib import Path

import numpy as np

from .config import Config, PlantConfig, dump_yaml
from .rundb import merge_truth, read_truth
from .procs import last_json_line, spawn, stop
from .rundb import read_events, read_meta, read_samples
from .verify import Profile, VerifyError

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

    def segment(self, cfg: Config, pc: PlantConfig, v0_mps: float, duration_s: float, profile: Profile,
                mode: str) -> dict[str, np.ndarray]:
        self.n += 1
        d = self.work / f"segment-{self.n:03d}"
        d.mkdir(parents=True, exist_ok=True)
        run_cfg = cfg.model_copy(deep=True)
        if self.interface == "remote":
            run_cfg.supervisor.stale_ms = max(run_cfg.supervisor.stale_ms, HUB_STALE_MS)
        (d / "config.yaml").write_text(dump_yaml(run_cfg))
        (d / "plant.yaml").write_text(dump_yaml(pc))
        common = ["-c", str(d / "config.yaml"), "--interface", self.interface, "--channel", self.channel]
        truth, db = d / "truth.sqlite", d / "run.sqlite"
        emu = spawn(["emulate", *common, "--plant", str(d / "plant.yaml"), "--profile", profile.to_json(),
                     "--initial-speed", repr(v0_mps), "--hold", "--duration", repr(duration_s),
                     "--truth", str(truth), "--json"], d / "emulator.log")
        dmn = None
        try:
            dmn = spawn(["run", *common, "--autostart", "--db", str(db), "--json"], d / "daemon.log")
            deadline = time.monotonic() + self.startup_timeout_s + duration_s
            while time.monotonic() < deadline and emu.poll() is None and dmn.poll() is None:
                time.sleep(0.05)
            if emu.poll() is None:
                why = "the daemon exited" if dmn.poll() is not None else "timed out"
                raise VerifyError(f"over the bus, segment {self.n} ({mode}): {why} before the emulator finished; "
                                  f"logs in {d}")
            e_rc, e_out = stop(emu, 10.0)
            d_rc, d_out = stop(dmn, 30.0)
        finally:
            for p in (emu, dmn):
                if p is not None and p.poll() is None:
                    p.kill()
        # the daemon is stopped after the emulator: its stale-sensor fault then is expected, and a run that ends
        # in a latched fault exits 3 (run.EXIT_FAULT); a fault while the plant ran is judged below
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
        s = read_samples(db)
        if len(tr["t_mono_ns"]) < 2 or not len(s["t_s"]):
            raise VerifyError(f"over the bus, segment {self.n}: no closed loop recorded; logs in {d}")
        t_mono = s["t_s"] + t0_ns * 1e-9
        t_start, t_end = tr["t_mono_ns"][0] * 1e-9, tr["t_mono_ns"][-1] * 1e-9
        # a fault while the plant ran spoils the segment (the one after the emulator has stopped -- stale
        # sensor -- is expected: the daemon is stopped after the emulator)
        faults = [(t, e) for t, lv, ev, e in read_events(db) if ev == "fault" and t + t0_ns * 1e-9 < t_end - 0.001]
        self.segments[-1]["faults_during_segment"] = [e.get("fault") for _, e in faults]
        if faults:
            t, e = faults[0]
            raise VerifyError(f"over the bus, segment {self.n} ({mode}): the daemon faulted ({e.get('fault')}) "
                              f"{t + t0_ns * 1e-9 - t_start:.3f} s into the segment; logs in {d}")
        keep = (t_mono >= t_start) & (t_mono <= t_end)
        out = {k: v[keep] for k, v in s.items()}
        # on the plant's own clock (its steps; the profile's time): where the emulator skipped deadlines the
        # plant stood still while the daemon's wall clock went on
        out["t_s"] = np.interp(t_mono[keep], tr["t_mono_ns"] * 1e-9, tr["t_s"] - tr["t_s"][0])
        return out
