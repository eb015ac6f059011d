"""Child processes, in one place: the environment every child of ours gets (child_env: not the systemd service,
this package importable), and for the orchestrating commands (demo, verify over the bus) `python -m vvdyno_rt
...` with stderr to a log file, stdout captured (their --json summary), and a SIGTERM-then-kill stop; ProcessPair,
the emulator and a daemon started and stopped together. The logger process (telemetry/logger.py) and the loopback
hub (bus/hub.py) start through child_env too."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path


_PACKAGE_ROOT = str(Path(__file__).resolve().parents[2])  # the folder that holds vvdyno_rt/


def child_env(**extra: str) -> dict[str, str]:
    """os.environ for a child: without systemd's NOTIFY_SOCKET / WATCHDOG_* (only the RT process is the service:
    a child that pinged the watchdog would hide a stalled daemon), with this package first on PYTHONPATH (a child
    imports the same code, installed or not), plus ``extra``."""
    env = dict(os.environ)
    for k in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID"):
        env.pop(k, None)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (_PACKAGE_ROOT, env.get("PYTHONPATH")) if p)
    env.update(extra)
    return env


def die_with_parent() -> None:
    """preexec_fn: the child gets SIGTERM when the process that spawned it dies, however it dies (SIGKILL, a
    crash): an orchestrator's daemon and emulator never outlive it (the daemon's SIGTERM is its safe stop). Linux
    prctl(PR_SET_PDEATHSIG); elsewhere nothing."""
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGTERM), 0, 0, 0)  # PR_SET_PDEATHSIG = 1
    except (OSError, AttributeError):
        pass


def spawn(argv: list[str], log_path: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "vvdyno_rt", *argv], stdout=subprocess.PIPE,
                            stderr=open(log_path, "wb"), stdin=subprocess.DEVNULL, env=child_env(),  # noqa: SIM115
                            preexec_fn=die_with_parent)  # noqa: PLW1509 - no threads run the spawning code's fork


def stop(proc: subprocess.Popen, timeout: float = 10.0) -> tuple[int, str]:
    """SIGTERM (if still running), wait up to `timeout`, then kill; (exit code, stdout)."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
    return proc.returncode, (out or b"").decode(errors="replace")


def last_json_line(text: str) -> dict:
    lines = [ln for ln in text.strip().splitlines() if ln.startswith("{")]
    return json.loads(lines[-1]) if lines else {}


class ProcessPair:
    """The plant emulator and a daemon as two child processes (`vvdyno-rt emulate ...`, `vvdyno-rt run ...`), the
    one way this package and its tests start and stop the pair (demo, the bus procedures, the two-process tests).

    start(): the emulator first, then (after `daemon_after_s`) the daemon, stderr to `workdir`/emulator.log and
    daemon.log, stdout captured (their --json summaries). wait(): until one of them exits, `deadline_s` passes or
    `stop_when()` is true. stop(first): SIGTERM to `first` ("daemon": its safe stop, then the emulator; "emulator":
    the plant's end, then the daemon), each waited for and killed past its timeout; the exit codes and stdouts are
    kept. Leaving the `with` block (an exception, Ctrl-C) stops whatever still runs, the daemon first."""

    def __init__(self, workdir: Path, emulator_argv: list[str], daemon_argv: list[str], *,
                 daemon_after_s: float = 0.0, spawner=None):
        self.workdir = Path(workdir)
        self.emulator_argv, self.daemon_argv = list(emulator_argv), list(daemon_argv)
        self.daemon_after_s = daemon_after_s
        self._spawn = spawner or spawn
        self.emulator: subprocess.Popen | None = None
        self.daemon: subprocess.Popen | None = None
        self.emulator_rc: int | None = None
        self.daemon_rc: int | None = None
        self.emulator_out = self.daemon_out = ""

    @property
    def emulator_log(self) -> Path:
        return self.workdir / "emulator.log"

    @property
    def daemon_log(self) -> Path:
        return self.workdir / "daemon.log"

    def start(self) -> ProcessPair:
        import time

        self.emulator = self._spawn(self.emulator_argv, self.emulator_log)
        if self.daemon_after_s > 0:
            time.sleep(self.daemon_after_s)
        self.daemon = self._spawn(self.daemon_argv, self.daemon_log)
        return self

    def __enter__(self) -> ProcessPair:
        return self.start()

    def __exit__(self, *exc) -> None:  # noqa: ANN002
        for p in (self.daemon, self.emulator):
            if p is not None and p.poll() is None:
                stop(p, 10.0)

    def running(self) -> bool:
        return all(p is not None and p.poll() is None for p in (self.emulator, self.daemon))

    def wait(self, deadline_s: float, *, stop_when=None, every=None, poll_s: float = 0.05) -> str:
        """Wait while both run: "emulator" / "daemon" (that one exited first), "timeout", or "stop" (stop_when()
        said so). every(): called each poll (a progress bar)."""
        import time

        deadline = time.monotonic() + deadline_s
        while True:
            if self.emulator.poll() is not None:
                return "emulator"
            if self.daemon.poll() is not None:
                return "daemon"
            if stop_when is not None and stop_when():
                return "stop"
            if time.monotonic() >= deadline:
                return "timeout"
            time.sleep(poll_s)
            if every is not None:
                every()

    def stop(self, first: str = "daemon", *, daemon_timeout_s: float = 20.0, emulator_timeout_s: float = 10.0) -> None:
        order = (("daemon", daemon_timeout_s), ("emulator", emulator_timeout_s))
        if first == "emulator":
            order = order[::-1]
        for name, timeout in order:
            rc, out = stop(getattr(self, name), timeout)
            setattr(self, f"{name}_rc", rc)
            setattr(self, f"{name}_out", out)

    def log_tail(self, name: str, chars: int = 3000) -> str:
        path = self.daemon_log if name == "daemon" else self.emulator_log
        try:
            return path.read_text(errors="replace")[-chars:]
        except OSError:
            return ""

    def last_log_line(self, name: str) -> str:
        lines = self.log_tail(name, 20000).strip().splitlines()
        return lines[-1][-300:] if lines else "no log"
