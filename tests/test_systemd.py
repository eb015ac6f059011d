"""The systemd units verify with systemd-analyze, carry the settings a test cell relies on, and the daemon
speaks the notify protocol (READY=1 once sensors are fresh, WATCHDOG=1 from the loop, STOPPING=1)."""

import configparser
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
UNITS = sorted((ROOT / "systemd").glob("*.service"))
INSTALL_PATH = "/opt/vvdyno-rt/bin/vvdyno-rt"


def unit(path: Path) -> configparser.ConfigParser:
    cp = configparser.ConfigParser(strict=False, interpolation=None)
    cp.optionxform = str
    cp.read_string(path.read_text())
    return cp


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed on this machine")
def test_systemd_analyze_verify_every_unit(tmp_path):
    exe = shutil.which("vvdyno-rt") or str(Path(sys.executable).with_name("vvdyno-rt"))  # a venv not on PATH
    assert Path(exe).is_file(), "vvdyno-rt is not installed (pip install -e .)"
    for u in UNITS:
        # the units name the documented install path; verify them against where it is installed here
        (tmp_path / u.name).write_text(u.read_text().replace(INSTALL_PATH, exe))
    cp = subprocess.run(["systemd-analyze", "verify", *[str(tmp_path / u.name) for u in UNITS]],
                        capture_output=True, text=True, env={**os.environ, "SYSTEMD_LOG_LEVEL": "info"})
    ours = [ln for ln in (cp.stdout + cp.stderr).splitlines() if any(u.name in ln for u in UNITS)]
    assert cp.returncode == 0 and not ours, cp.stdout + cp.stderr


def test_daemon_unit_settings():
    u = unit(ROOT / "systemd/vvdyno-rt.service")["Service"]
    assert u["Type"] == "notify" and u["Restart"] == "on-failure"
    assert u["WatchdogSec"] and u["CPUSchedulingPolicy"] == "fifo"
    assert u["LimitMEMLOCK"] == "infinity" and u["LimitRTPRIO"] and u["TimerSlackNSec"]
    assert u["KillMode"] == "mixed"
    assert "/etc/vvdyno-rt/" in u["ExecStart"] and INSTALL_PATH in u["ExecStart"]
    assert "RestrictRealtime" not in u


def test_can0_network_files():
    net = unit(ROOT / "systemd/80-can0.network")
    assert net["Match"]["Name"] == "can0" and net["CAN"]["BitRate"] == "1M"
    link = unit(ROOT / "systemd/80-can0.link")
    assert int(link["Link"]["TransmitQueueLength"]) >= 100
    svc = (ROOT / "systemd/vvdyno-can0.service").read_text()
    assert "bitrate 1000000" in svc and "txqueuelen 1000" in svc


def test_notify_protocol_ready_watchdog_stopping(tmp_path):
    """The daemon against a NOTIFY_SOCKET the test binds, with WATCHDOG_USEC, on the loopback hub + emulator."""
    import sys

    sys.path.insert(0, str(Path(__file__).parent))
    from twoproc import HUB_STALE_MS, Rig, finish, kill_spawned, vvdyno
    from vvdyno_rt.bus.hub import CanHub

    sock_path = tmp_path / "notify.sock"
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    srv.bind(str(sock_path))
    srv.settimeout(0.2)
    hub = CanHub("notify", rt_priority=60)
    url = hub.start()
    try:
        rig = Rig("remote", url, stale_ms=HUB_STALE_MS)
        emu = vvdyno("emulate", *rig.sets(), *rig.bus_args(), log=tmp_path / "emu.log")
        env_keep = dict(os.environ)
        os.environ["NOTIFY_SOCKET"] = str(sock_path)
        os.environ["WATCHDOG_USEC"] = "200000"  # 0.2 s: ping every 0.1 s
        try:
            dmn = vvdyno("run", *rig.sets(), *rig.bus_args(), "--no-db", "--json", log=tmp_path / "d.log")
        finally:
            os.environ.clear()
            os.environ.update(env_keep)
        msgs: list[tuple[float, str]] = []
        end = time.monotonic() + 40
        while time.monotonic() < end:
            try:
                msgs.append((time.monotonic(), srv.recv(4096).decode()))
            except socket.timeout:
                pass
            if sum("WATCHDOG=1" in m for _, m in msgs) >= 20:
                break
        rc, _ = finish(dmn, signal.SIGTERM)
        try:
            while True:
                msgs.append((time.monotonic(), srv.recv(4096).decode()))
        except socket.timeout:
            pass
        finish(emu)
    finally:
        kill_spawned()
        hub.stop()
        srv.close()
    text = [m for _, m in msgs]
    assert rc == 0, (tmp_path / "d.log").read_text()[-2000:]
    assert any("READY=1" in m for m in text), text[:10]
    ready_i = next(i for i, m in enumerate(text) if "READY=1" in m)
    dogs = [t for (t, m) in msgs if "WATCHDOG=1" in m]
    assert len(dogs) >= 20
    gaps = [b - a for a, b in zip(dogs, dogs[1:])]
    assert max(gaps) < 0.2  # always within the watchdog interval
    assert "STOPPING=1" in text[-1] or any("STOPPING=1" in m for m in text[ready_i:])


def test_watchdog_ping_survives_an_overrun_on_the_due_tick():
    """A ping that falls due on an overrun tick goes out on the next healthy tick, not a whole ping period
    later (which, with pings every WatchdogSec / 2, would reach WatchdogSec and get the daemon killed)."""
    import can

    from vvdyno_rt.bus.codec import Codec
    from vvdyno_rt.bus.config import CanConfig
    from vvdyno_rt.config import Config
    from vvdyno_rt.runtime.daemon import Daemon

    class Dog:
        def __init__(self):
            self.pings: list[int] = []
            self.now = 0

        def watchdog_interval_s(self):
            return 0.2

        def watchdog(self):
            self.pings.append(self.now)
            return True

        def ready(self, *_a):
            return True

        def status(self, *_a):
            return True

    cfg = Config(can=CanConfig(interface="virtual", channel="dog"))
    bus = can.Bus(interface="virtual", channel="dog-test", receive_own_messages=False)
    try:
        dog = Dog()
        d = Daemon(cfg, bus, Codec(cfg.can), autostart=False, notifier=dog)
        d._measure_compute = False
        d.start(0)
        period = 1_000_000
        # overruns on every tick a ping falls due (100, 200, ... ms), each lasting two ticks
        for k in range(1, 1001):
            dog.now = now = k * period
            over = 1 if (k % 100) in (0, 1) else 0
            d.tick(now, consecutive_overruns=over)
    finally:
        bus.shutdown()
    gaps = [(b - a) / 1e6 for a, b in zip(dog.pings, dog.pings[1:])]
    assert len(dog.pings) >= 9, dog.pings
    assert max(gaps) <= 103, gaps  # ms: the due ping slips by the two overrun ticks, not by 100 ms
