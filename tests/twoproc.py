"""Helpers for the two-process tests: a transport (loopback hub, or real SocketCAN vcan0), the emulator and
the daemon as real OS processes, and a probe on the same bus that watches and injects frames."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import can

from vvdyno_rt.runtime.procs import ProcessPair

from vvdyno_rt.bus.codec import Codec

from vvdyno_rt.bus.auth import ControlClient
from vvdyno_rt.bus.config import CanConfig, read_control_key, write_control_key

IN_GUEST = os.environ.get("VVDYNO_IN_GUEST") == "1"


def _rt_capable() -> bool:
    """Can this user's processes get SCHED_FIFO (root, or an RT rlimit)? Without it the emulator, the daemon
    and the relay compete with everything else on the machine for the CPU."""
    try:
        pol, par = os.sched_getscheduler(0), os.sched_getparam(0)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
        os.sched_setscheduler(0, pol, par)
        return True
    except (OSError, AttributeError):
        return False


RT_OK = _rt_capable()
# the hub pair's staleness limit: 50 ms with SCHED_FIFO (its delivery gaps reach ~17 ms, more under load); without
# it (a normal user) a busy machine delays a process by tens of ms, which is scheduling, not a stale cell
HUB_STALE_MS = 50.0 if RT_OK else 200.0  # the demo's hub setting; 25 ms faulted the closed loop under a CPU hog


# The 1 kHz tuning (omega_n 150, lambda 300) has a GM of 2.5 dB at 100 Hz: the loop rings and saturates. At the
# guest's 100 Hz: omega_n 40 (GM 9.9 dB, PM 46 deg), lambda 60, observer poles 100 rad/s (sim: U saturated 0.2 %).
LOW_RATE_TUNING = ["controller.feedback.omega_n_rad_s=40", "controller.feedforward.lambda_rad_s=60",
                   "controller.observer.pole_rad_s=100"]
# ... and its loop limits: the TCG guest (Python ~20x slower, vCPUs competing with the host) wakes a process
# 30-60 ms late now and then and, on a busy host, for many ticks in a row, and its realtime plant then skips
# steps (the controller's feedback winds against a plant that stood still): the gap rule at 10 periods
# (100 ms), 100 consecutive overruns and 10 s of saturation, so that the guest's speed does not fault a test
# about something else (those faults themselves are tested on the host: tests/test_daemon.py,
# test_supervisor.py, test_twoproc.py)
LOW_RATE_LIMITS = ["supervisor.gap_safe_periods=10", "supervisor.max_consecutive_overruns=100",
                   "supervisor.saturation_hold_s=10"]


# This VM now and then stalls a process for 50-100 ms (steal time): on the hub, where no test is about a
# stall, the one-stall OVERRUN fault (50 periods by default) is set to 200 periods so such a stall does not
# fault a test about something else (tests/test_daemon.py and test_supervisor.py test the fault itself)
HUB_STALL = ["supervisor.max_stall_periods=200"]


def control_key_file(directory: Path) -> Path:
    """A root-only (0600) AES-128 key file in ``directory`` for authenticated ControlRequests: give it to a
    Rig (``Rig(..., key_file=control_key_file(tmp_path))``), which passes it to both processes as
    ``can.control_key_file``; the Probe then signs its requests with it (Probe.request / keep_enabled /
    reset_fault)."""
    path = Path(directory) / "control.key"
    if not path.exists():
        write_control_key(path)
    return path


@dataclass
class Rig:
    interface: str
    channel: str
    rate_hz: float = 1000.0
    stale_ms: float = 4.0
    extra: list[str] = field(default_factory=list)
    key_file: Path | None = None  # can.control_key_file of the daemon (and the Probe's signing key)

    @property
    def dt(self) -> float:
        return 1.0 / self.rate_hz

    def set_values(self) -> list[str]:
        """The config overrides of this rig (dotted=value), for the processes and for the reference sim."""
        s = [f"loop.rate_hz={self.rate_hz}", f"supervisor.stale_ms={self.stale_ms}"]
        if self.rate_hz < 500:
            s += LOW_RATE_TUNING + LOW_RATE_LIMITS
        if self.interface == "remote":
            s += HUB_STALL
        if self.key_file is not None:
            s.append(f"can.control_key_file={self.key_file}")
        return s + self.extra

    def sets(self) -> list[str]:
        return [a for x in self.set_values() for a in ("--set", x)]

    def bus_args(self) -> list[str]:
        return ["--interface", self.interface, "--channel", self.channel]

    def can_config(self) -> CanConfig:
        return CanConfig(interface=self.interface, channel=self.channel)

    def open_bus(self, ids: list[int] | None = None) -> can.BusABC:
        if self.interface == "remote":
            return can.Bus(interface="remote", channel=self.channel, ignore_config=True)
        filters = [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ids] if ids else None
        return can.Bus(interface=self.interface, channel=self.channel, ignore_config=True, can_filters=filters)


_SPAWNED: list[subprocess.Popen] = []


def vvdyno(*argv: str, log: Path) -> subprocess.Popen:
    env = dict(os.environ)
    p = subprocess.Popen([sys.executable, "-m", "vvdyno_rt", *argv], stdout=subprocess.PIPE,
                         stderr=open(log, "wb"), stdin=subprocess.DEVNULL, env=env)  # noqa: SIM115
    _SPAWNED.append(p)
    return p


def pair(workdir: Path, emulator_argv: list[str], daemon_argv: list[str], *, daemon_after_s: float = 0.0) -> ProcessPair:
    """The emulator and the daemon started through the product's ProcessPair (runtime/procs.py), as demo and the bus
    procedures start them, each process registered for the teardown (kill_spawned); logs workdir/emulator.log and
    workdir/daemon.log."""
    return ProcessPair(workdir, emulator_argv, daemon_argv, daemon_after_s=daemon_after_s,
                       spawner=lambda argv, log: vvdyno(*argv, log=log)).start()


def kill_spawned() -> None:
    """Teardown: nothing a test started may outlive it (a FIFO daemon left running starves the next test)."""
    while _SPAWNED:
        p = _SPAWNED.pop()
        if p.poll() is None:
            p.kill()
            try:
                p.wait(5)
            except subprocess.TimeoutExpired:
                pass


def finish(proc: subprocess.Popen, sig: int | None = signal.SIGTERM, timeout: float = 30.0) -> tuple[int, dict | None]:
    if sig is not None and proc.poll() is None:
        proc.send_signal(sig)
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
    js = None
    for line in reversed((out or b"").decode(errors="replace").splitlines()):
        try:
            js = json.loads(line)
            break
        except ValueError:
            continue
    return proc.returncode, js


def diagnose(tmp_path: Path, probe: "Probe | None" = None, db: Path | None = None) -> str:
    """What a failing assertion about the daemon shows: its state and fault on the bus, the supervisor's
    events (run database, else the daemon's own JSON log lines), and the tails of both processes' logs."""
    from vvdyno_rt.runtime.supervisor import Fault, State

    out = []
    if probe is not None:
        st, fc = probe.controller_state(), probe.fault_code()
        out.append(f"bus: ControllerStatus state {State(st).name if st is not None else None}, fault "
                   f"{Fault(fc).name if fc is not None else None} (code {fc}); "
                   f"{len(probe.of('DynoCommand'))} DynoCommand frames seen")
    db = db or (tmp_path / "run.sqlite")
    evs: list[str] = []
    if db.exists():
        try:
            from vvdyno_rt.telemetry.rundb import read_events

            evs = [f"  t={e[0]:.3f} {e[1]} {e[2]} {e[3]}" for e in read_events(db)][-15:]
        except Exception as e:  # noqa: BLE001 - the logger may be mid-write
            evs = [f"  (events unreadable: {e!r})"]
    dlog = tmp_path / "daemon.log"
    if not evs and dlog.exists():  # the daemon logs every supervisor event as a JSON line
        for ln in dlog.read_text(errors="replace").splitlines():
            try:
                js = json.loads(ln)
            except ValueError:
                continue
            if isinstance(js, dict) and js.get("event") in ("state", "fault", "fault_also", "reset"):
                evs.append("  " + ln)
        evs = evs[-15:]
    out.append("supervisor events (last 15):\n" + ("\n".join(evs) or "  (none)"))
    if db.exists():  # what the loop saw and did in its last second: the numbers behind a fault
        try:
            import numpy as np

            from vvdyno_rt.telemetry.rundb import read_samples

            sm = read_samples(db)
            t = sm["t_s"]
            if len(t):
                k = t >= t[-1] - 1.0
                flags = sm["flags"][k].astype(int)
                out.append(
                    f"last 1 s of samples ({int(k.sum())} ticks to t={t[-1]:.2f}): w {np.nanmin(sm['w_rad_s'][k]):.1f}.."
                    f"{np.nanmax(sm['w_rad_s'][k]):.1f} rad/s, w_v {np.nanmin(sm['w_v_rad_s'][k]):.1f}.."
                    f"{np.nanmax(sm['w_v_rad_s'][k]):.1f}, U {np.nanmin(sm['u'][k]):.2f}..{np.nanmax(sm['u'][k]):.2f}, "
                    f"u_ff {np.nanmin(sm['u_ff'][k]):.2f}..{np.nanmax(sm['u_ff'][k]):.2f}, saturated "
                    f"{int(((flags & 3) != 0).sum())}, no new cell {int(((flags >> 8) & 1).sum())}, overrun "
                    f"{int(((flags >> 9) & 1).sum())}, dp {np.nanmin(sm['dp_pa'][k]) / 6894.76:.0f} psi")
        except Exception as e:  # noqa: BLE001 - the logger may be mid-write
            out.append(f"(samples unreadable: {e!r})")
    for name, n in (("daemon.log", 40), ("emulator.log", 20)):
        p = tmp_path / name
        if p.exists():
            out.append(f"--- {name} (last {n} lines)\n" + "\n".join(p.read_text(errors="replace").splitlines()[-n:]))
    return "\n".join(out)


class Probe:
    """A third node on the bus: records every frame (with the monotonic time it arrived) and sends frames."""

    def __init__(self, rig: Rig, files: tuple[str, ...] = ()):
        """files: config layers whose can: section the processes use (a device profile: the drive's command is
        then the profile's message, which `of("DynoCommand")` and the tick counts follow)."""
        cfg = rig.can_config()
        if files:
            from vvdyno_rt.config import load_config

            cfg = load_config(list(files)).can.model_copy(update={"interface": cfg.interface, "channel": cfg.channel,
                                                                  "control_key_file": None})
        self.codec = Codec(cfg)
        # SocketCAN: kernel filters for what the probe watches (a flood of other IDs must not load it)
        self.bus = rig.open_bus([self._msg(n).frame_id for n in ("DynoCommand", "ControllerStatus")])
        self.frames: list[tuple[float, can.Message]] = []
        self._counts: dict[int, int] = {}  # frames seen per ID
        self._stop = False
        self._lock = threading.Lock()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()
        # the automation system's side: authenticated ControlRequests (unauthenticated without rig.key_file,
        # which a daemon refuses) and an enable refresher (the daemon's enable expires after enable_timeout_ms)
        self.control = ControlClient(self.codec, read_control_key(rig.key_file) if rig.key_file else None)
        self.enabled = False
        self._refresh: threading.Thread | None = None
        self._refresh_stop = threading.Event()

    # ---- ControlRequest (authenticated with the rig's key)
    def request(self, enable: bool, reset: bool = False) -> None:
        """One authenticated ControlRequest."""
        self.send(self.control.request(enable, reset))

    def keep_enabled(self, on: bool = True, period_s: float = 0.1, *, send_stop: bool = True) -> None:
        """on: send an enable now and refresh it every ``period_s`` from a thread (as the automation system
        must); off: stop refreshing and (``send_stop``) send a stop request -- without it the enable just
        expires in the daemon after supervisor.enable_timeout_ms."""
        if on and self._refresh is None:
            self.enabled = True
            self._refresh_stop.clear()

            def refresh() -> None:
                while not self._refresh_stop.is_set():
                    try:
                        self.request(True)
                    except Exception:  # noqa: BLE001 - bus gone at teardown
                        pass
                    self._refresh_stop.wait(period_s)

            self._refresh = threading.Thread(target=refresh, daemon=True)
            self._refresh.start()
        elif not on:
            self.enabled = False
            self._refresh_stop.set()
            if self._refresh is not None:
                self._refresh.join(2.0)
                self._refresh = None
            if send_stop:
                self.request(False)

    def reset_fault(self) -> None:
        """A reset pulse (rising edge, then released), with the current enable."""
        self.request(self.enabled, True)
        time.sleep(0.05)
        self.request(self.enabled, False)

    def _run(self) -> None:
        # a starved reader backs the relay up for everyone: give this thread (only) RT priority, best effort
        try:
            os.sched_setscheduler(threading.get_native_id(), os.SCHED_FIFO, os.sched_param(50))
        except (OSError, AttributeError):
            pass
        while not self._stop:
            try:
                m = self.bus.recv(0.05)
            except Exception:  # noqa: BLE001 - bus gone at teardown
                time.sleep(0.01)
                continue
            if m is not None:
                with self._lock:
                    self.frames.append((time.monotonic(), m))
                    self._counts[m.arbitration_id] = self._counts.get(m.arbitration_id, 0) + 1

    def send(self, msg: can.Message) -> None:
        self.bus.send(msg)

    def _msg(self, name: str):  # noqa: ANN202
        """Our message `name`; DynoCommand / DynoStatus: the drive profile's (ours by default)."""
        return {"DynoCommand": self.codec.drive_command_message,
                "DynoStatus": self.codec.drive_status_message}.get(name) or self.codec.messages[name]

    def of(self, name: str) -> list[tuple[float, can.Message]]:
        fid = self._msg(name).frame_id
        with self._lock:
            return [(t, m) for t, m in self.frames if m.arbitration_id == fid and not m.is_error_frame]

    def decoded(self, name: str) -> list[tuple[float, dict]]:
        msg = self._msg(name)
        out = []
        for t, m in self.of(name):
            try:
                out.append((t, msg.decode(m.data, decode_choices=False)))
            except Exception:  # noqa: BLE001 - injected garbage
                continue
        return out

    def newest(self, name: str) -> dict | None:
        """The newest decodable frame of `name` (decoding backwards from the end: a poll every 20 ms that decoded
        every frame seen so far cost the TCG guest's CPU more the longer a test ran)."""
        msg = self._msg(name)
        with self._lock:  # newest first, without copying what has been recorded
            found = (m for _, m in reversed(self.frames) if m.arbitration_id == msg.frame_id and not m.is_error_frame)
            candidates = [m for _, m in zip(range(64), found)]  # garbage frames are skipped: a few more than one
        for m in candidates:
            try:
                return msg.decode(m.data, decode_choices=False)
            except Exception:  # noqa: BLE001 - injected garbage
                continue
        return None

    def commands(self) -> list[tuple[float, float, bool]]:
        """(arrival time, U, enable) of each drive command seen (the profile's message and scaling)."""
        out = []
        for t, m in self.of("DynoCommand"):
            c = self.codec.decode_dyno_command(m)
            if c is not None:
                out.append((t, c.u, c.enable))
        return out

    def controller_state(self) -> int | None:
        d = self.newest("ControllerStatus")
        return int(d["CS_State"]) if d else None

    def fault_code(self) -> int | None:
        d = self.newest("ControllerStatus")
        return int(d["CS_FaultCode"]) if d else None

    def count(self, name: str) -> int:
        with self._lock:
            return self._counts.get(self._msg(name).frame_id, 0)

    def ticks(self, n: int, timeout: float) -> bool:
        """Until the daemon has sent n more DynoCommands (one a tick): n of its ticks have run since the call,
        whatever the machine's speed -- where a fixed sleep scaled for the slowest guest wastes the fast case."""
        end = time.monotonic() + timeout
        target = self.count("DynoCommand") + n
        while time.monotonic() < end:
            if self.count("DynoCommand") >= target:
                return True
            time.sleep(0.01)
        return False

    def quiet(self, name: str = "DynoCommand", quiet_s: float = 0.3, timeout: float = 30.0) -> None:
        """Until no `name` frame has arrived for quiet_s: what was in flight when its sender stopped is in."""
        fid = self._msg(name).frame_id
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            with self._lock:
                last = next((t for t, m in reversed(self.frames) if m.arbitration_id == fid), 0.0)
            if time.monotonic() - last >= quiet_s:
                return
            time.sleep(0.05)

    def wait_state(self, state: int, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.controller_state() == state:
                return True
            time.sleep(0.02)
        return False

    def close(self) -> None:
        self._refresh_stop.set()
        if self._refresh is not None:
            self._refresh.join(2.0)
        self._stop = True
        self._t.join(2.0)
        try:
            self.bus.shutdown()
        except Exception:  # noqa: BLE001
            pass
