"""Progress of the long commands (sim, verify, demo): a bar on stderr when it is a terminal (a real pty here),
nothing when stderr is a pipe or with --json, so a script's output stays what it was."""

import os
import pty
import select
import subprocess
import sys

import pytest

pytestmark = pytest.mark.skipif(sys.platform != "linux", reason="needs a pty (Linux)")


def run_on_pty(args: list[str], timeout_s: float = 120.0) -> tuple[int, str, str]:
    """Run the CLI with stderr on a pseudo-terminal; returns (exit code, stdout, what the terminal received)."""
    master, slave = pty.openpty()
    env = dict(os.environ, TERM="xterm", COLUMNS="120")
    p = subprocess.Popen([sys.executable, "-m", "vvdyno_rt", *args], stdout=subprocess.PIPE, stderr=slave,
                         stdin=subprocess.DEVNULL, env=env)
    os.close(slave)
    buf = b""
    try:
        while True:
            r, _, _ = select.select([master], [], [], 0.2)
            if r:
                try:
                    data = os.read(master, 65536)
                except OSError:  # the child closed the pty
                    break
                if not data:
                    break
                buf += data
            elif p.poll() is not None:
                break
        out = p.stdout.read().decode()
        rc = p.wait(timeout=timeout_s)
    finally:
        os.close(master)
        if p.poll() is None:
            p.kill()
    return rc, out, buf.decode(errors="replace")


def test_sim_shows_a_bar_on_a_terminal_and_nothing_with_json():
    rc, out, term = run_on_pty(["sim", "--duration", "30", "--no-db"])
    assert rc == 0 and "speed_track_rms_rpm" in out
    assert "sim udds" in term and "/30 s" in term, term[:400]  # the bar, in simulated seconds of the cycle
    rc, out, term = run_on_pty(["sim", "--duration", "30", "--no-db", "--json"])
    assert rc == 0 and out.strip().startswith("{") and "sim udds" not in term and "\x1b[" not in term


def test_sim_piped_stderr_stays_clean():
    p = subprocess.run([sys.executable, "-m", "vvdyno_rt", "sim", "--duration", "10", "--no-db"],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0 and "\x1b[" not in p.stderr and "sim udds" not in p.stderr


def test_verify_counts_its_segments_on_a_terminal():
    rc, out, term = run_on_pty(["verify", "response", "--no-db"])
    assert rc in (0, 1) and "verify response" in out  # the verdict is the procedure's; the bar is what is tested
    assert "verify response" in term and "segments" in term and "response" in term, term[:400]


def test_report_counts_its_figures_on_a_terminal(tmp_path):
    pytest.importorskip("matplotlib", reason="the report needs matplotlib (the report extra)")
    db = tmp_path / "r.sqlite"
    p = subprocess.run([sys.executable, "-m", "vvdyno_rt", "sim", "--duration", "5", "--db", str(db), "--json"],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    rc, out, term = run_on_pty(["report", str(db), "--out", str(tmp_path / "rep")])
    assert rc == 0 and "report:" in out
    assert "report" in term and "figures" in term and ".png" in term, term[:400]  # the bar names each figure
