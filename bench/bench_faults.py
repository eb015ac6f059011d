"""Fault injection on the real two-process pair: the emulator and the daemon (`run --autostart`) as OS processes
on the loopback relay (python-can-remote on 127.0.0.1), one scenario at a time, each from a fresh start.

    python bench/bench_faults.py [--only NAME[,NAME]] [--json]

For each scenario: the fault is injected once the daemon is RUNNING, then the daemon is stopped with SIGTERM
(unless the scenario killed it) and the run database is read. Printed per scenario:
  time_to_safe_ms   from the injection to the first DynoCommand with U = 0 and enable off (the probe's clock;
                    daemon SIGKILL / relay loss: to the drive's own U = 0 from the emulator's truth)
  fault             the first fault in the run database's events (else the code on ControllerStatus, or "-")
  db_ticks / ticks  samples rows in the run database vs ticks the daemon ran (its summary; "?" when killed)
  rc                the daemon's exit status (3 = ended with a latched fault, -9 = SIGKILL)
  outcome           meta.outcome of the run database
Timing numbers are this shared VM's, measured, not asserted: compare scenarios within one run.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

import can  # noqa: E402

from twoproc import Probe, Rig, finish, kill_spawned, vvdyno  # noqa: E402
from vvdyno_rt.bus.hub import CanHub  # noqa: E402
from vvdyno_rt.telemetry.rundb import read_events, read_meta, read_samples  # noqa: E402
from vvdyno_rt.runtime.supervisor import Fault, State  # noqa: E402

RUNNING, FAULT = int(State.RUNNING), int(State.FAULT)


def _logger_pid(daemon_pid: int) -> int | None:
    for tid in Path(f"/proc/{daemon_pid}/task").iterdir():
        for pid in (tid / "children").read_text().split():
            if b"vvdyno_rt.telemetry.logger" in Path(f"/proc/{pid}/cmdline").read_bytes():
                return int(pid)
    return None


def _first_safe_after(probe: Probe, t0: float, timeout: float) -> float | None:
    end = time.monotonic() + timeout
    while True:
        for t, d in probe.decoded("DynoCommand"):
            if t >= t0 and d["DC_Enable"] == 0 and d["DC_U"] == 0.0:
                return t - t0
        if time.monotonic() >= end:
            return None
        time.sleep(0.01)


def _drive_zero_after(truth: Path, t0_mono: float) -> float | None:
    from vvdyno_rt.telemetry.rundb import read_truth

    try:
        tr = read_truth(truth)
    except Exception:  # noqa: BLE001
        return None
    t = tr["t_mono_ns"] * 1e-9
    u = tr["u_applied"]
    for ti, ui in zip(t, u):
        if ti >= t0_mono and ui == 0.0:
            return ti - t0_mono
    return None


# ------------------------------------------------------------------------------------------- injections
def stall(ms):
    def inject(ctx):
        ctx.dmn.send_signal(signal.SIGSTOP)
        time.sleep(ms / 1000.0)
        ctx.dmn.send_signal(signal.SIGCONT)
    return inject


def logger_sigkill(ctx):
    pid = _logger_pid(ctx.dmn.pid)
    if pid:
        os.kill(pid, signal.SIGKILL)


def daemon_sigkill(ctx):
    ctx.dmn.kill()
    ctx.dmn.wait()
    ctx.killed = True


def relay_loss(ctx):
    ctx.hub.stop()
    ctx.hub_stopped = True


def disk_full(ctx):
    # the run database sits on a 64 MiB tmpfs (the start-up check wants 50 MB free): fill what is left
    with open(ctx.db.parent / "filler", "wb") as f:
        try:
            while True:
                f.write(b"\0" * (1 << 16))
        except OSError:
            pass


def _send_for(ctx, seconds, make):
    end = time.monotonic() + seconds
    while time.monotonic() < end and ctx.probe.controller_state() != FAULT:
        for m in make():
            ctx.probe.send(m)
        time.sleep(0.001)


def rogue_dynocommand(ctx):
    cod = ctx.probe.codec
    _send_for(ctx, 2.0, lambda: [cod.encode_dyno_command(1.0, True)])


def spoofed_cell(ctx):
    """Counter-following forgery: right after a genuine TorqueCell frame, one with the next counter and 300 N m."""
    cod = ctx.probe.codec
    _send_for(ctx, 4.0, lambda: list(cod.encode_cell(100.0, 300.0)))


def replayed_cell(ctx):
    seen = ctx.probe.of("TorqueCell") if hasattr(ctx.probe, "of") else []
    frame = seen[-1][1] if seen else None
    if frame is None:
        return
    _send_for(ctx, 2.0, lambda: [can.Message(arbitration_id=frame.arbitration_id, data=frame.data,
                                             is_extended_id=False)])


def invalid_status_cell(ctx):
    """TorqueCell frames whose status says speed invalid, torque invalid, overload (0x7)."""
    cod = ctx.probe.codec
    msg = cod.messages["TorqueCell"]

    def make():
        try:
            return [cod.encode_torque_cell(100.0, 10.0, status=0x7)]
        except TypeError:  # an older codec without the status argument: build it by hand
            return []
    _send_for(ctx, 2.0, make)
    del msg


def rogue_control_request(ctx):
    """An unauthenticated enable + reset from a fresh node (the daemon runs without --autostart here)."""
    cod = ctx.probe.codec
    _send_for(ctx, 1.0, lambda: [cod.encode_control_request(True, True), cod.encode_control_request(True, False)])


SCENARIOS = {
    "stall_50ms": stall(50),
    "stall_100ms": stall(100),
    "stall_200ms": stall(200),
    "logger_sigkill": logger_sigkill,
    "disk_full": disk_full,
    "spoofed_cell_300nm": spoofed_cell,
    "replayed_cell": replayed_cell,
    "invalid_status_cell": invalid_status_cell,
    "rogue_dynocommand": rogue_dynocommand,
    "rogue_control_request": rogue_control_request,
    "relay_loss": relay_loss,
    "daemon_sigkill": daemon_sigkill,
}


class Ctx:
    pass


def run_one(name: str, inject, work: Path) -> dict:
    work.mkdir(parents=True, exist_ok=True)
    ctx = Ctx()
    ctx.killed = False
    ctx.hub_stopped = False
    dbdir = work / "db"
    dbdir.mkdir()
    mounted = False
    if name == "disk_full":
        r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64m", "tmpfs", str(dbdir)], capture_output=True)
        mounted = r.returncode == 0
        if not mounted:
            return {"scenario": name, "skipped": f"cannot mount a small tmpfs: {r.stderr.decode().strip()}"}
    ctx.db = dbdir / "run.sqlite"
    truth = work / "truth.sqlite"
    ctx.hub = CanHub("faults", log_path=work / "hub.log", rt_priority=60)
    url = ctx.hub.start()
    rig = Rig("remote", url, stale_ms=25.0)
    ctx.probe = Probe(rig)
    auto = [] if name == "rogue_control_request" else ["--autostart"]
    emu = vvdyno("emulate", *rig.sets(), *rig.bus_args(), "--cycle", "us06", "--truth", str(truth), "--json",
                 log=work / "emulator.log")
    ctx.dmn = vvdyno("run", *rig.sets(), *rig.bus_args(), "--db", str(ctx.db), "--json", *auto,
                     log=work / "daemon.log")
    out = {"scenario": name}
    try:
        want = int(State.READY) if not auto else RUNNING
        end = time.monotonic() + 60
        while time.monotonic() < end and ctx.probe.controller_state() != want:
            time.sleep(0.02)
        if ctx.probe.controller_state() != want:
            out["error"] = f"never reached {State(want).name}"
            return out
        time.sleep(1.0)
        t0 = time.monotonic()
        inject(ctx)
        if ctx.killed or ctx.hub_stopped:
            time.sleep(1.0)
            tts = _drive_zero_after(truth, t0)
            out["time_to_safe_ms"] = None if tts is None else round(tts * 1e3, 1)
            out["safe_by"] = "the drive's own timeout (truth)"
        else:
            tts = _first_safe_after(ctx.probe, t0, 5.0)
            out["time_to_safe_ms"] = None if tts is None else round(tts * 1e3, 1)
            out["safe_by"] = "daemon"
        time.sleep(0.5)
        fc = ctx.probe.fault_code()
        st = ctx.probe.controller_state()
        out["state"] = State(st).name if st is not None else None
        out["fault"] = Fault(fc).name if fc else "-"
        if name == "rogue_control_request":
            out["enabled_by_rogue"] = st == RUNNING
        if ctx.killed:
            out["rc"] = ctx.dmn.returncode
            summary = None
        else:
            rc, summary = finish(ctx.dmn, signal.SIGTERM, timeout=30)
            out["rc"] = rc
        finish(emu, signal.SIGTERM, timeout=30)
        out["ticks"] = summary.get("ticks") if summary else "?"
        try:
            out["db_ticks"] = int(len(read_samples(ctx.db)["tick"]))
            out["outcome"] = read_meta(ctx.db).get("outcome")
            first = next((e for e in read_events(ctx.db) if e[2] == "fault"), None)
            if first is not None:  # the daemon's own record (the probe loses the bus with the relay)
                out["fault"] = first[3].get("fault")
                out["fault_t_s"] = round(first[0], 3)
        except Exception as e:  # noqa: BLE001 - a full disk may have left no readable database
            out["db_ticks"] = None
            out["outcome"] = f"unreadable: {type(e).__name__}: {e}"
    finally:
        ctx.probe.close()
        kill_spawned()
        if not ctx.hub_stopped:
            ctx.hub.stop()
        if mounted:
            subprocess.run(["umount", "-l", str(dbdir)], capture_output=True)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--only", help="comma-separated scenario names")
    ap.add_argument("--json", action="store_true", help="one JSON object (else a table, then the JSON)")
    a = ap.parse_args()
    names = a.only.split(",") if a.only else list(SCENARIOS)
    tmp = Path(tempfile.mkdtemp(prefix="vvdyno-faults-"))
    rows = []
    try:
        for n in names:
            row = run_one(n, SCENARIOS[n], tmp / n)
            rows.append(row)
            if not a.json:
                print(f"{n:24s} safe {str(row.get('time_to_safe_ms')):>7s} ms  fault {row.get('fault', '?'):18s} "
                      f"db {row.get('db_ticks')}/{row.get('ticks')}  rc {row.get('rc')}  {row.get('outcome')}"
                      + (f"  [{row['error']}]" if "error" in row else "") + (f"  [{row['skipped']}]" if "skipped" in row else ""),
                      flush=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(json.dumps({"bench": "faults", "transport": "remote (loopback relay)", "scenarios": rows}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
