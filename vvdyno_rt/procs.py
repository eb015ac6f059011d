"""Child processes of the orchestrating commands (demo, verify over the bus): `python -m vvdyno_rt ...` with
stderr to a log file, stdout captured (their --json summary), and a SIGTERM-then-kill stop."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path


def spawn(argv: list[str], log_path: Path) -> subprocess.Popen:
    env = dict(os.environ)
    for k in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID"):  # the children are not the service
        env.pop(k, None)
    return subprocess.Popen([sys.executable, "-m", "vvdyno_rt", *argv], stdout=subprocess.PIPE,
                            stderr=open(log_path, "wb"), stdin=subprocess.DEVNULL, env=env)  # noqa: SIM115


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
