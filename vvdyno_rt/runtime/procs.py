"""Child processes, in one place: the environment every child of ours gets (child_env: not the systemd service,
this package importable), and for the orchestrating commands (demo, verify over the bus) `python -m vvdyno_rt
...` with stderr to a log file, stdout captured (their --json summary), and a SIGTERM-then-kill stop. The
logger process (telemetry/logger.py) and the loopback hub (bus/hub.py) start through child_env too."""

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
