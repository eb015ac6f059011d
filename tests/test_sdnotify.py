"""systemd notify against real AF_UNIX datagram sockets (a path and an abstract name)."""

from __future__ import annotations

import os
import secrets
import socket
import time

import pytest

from vvdyno_rt.runtime.sdnotify import SdNotifier, parse_notify_address, watchdog_interval_s


@pytest.fixture(params=["path", "abstract"])
def receiver(request, tmp_path):
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    if request.param == "path":
        addr = str(tmp_path / "notify.sock")
        s.bind(addr)
        env_value = addr
    else:
        name = f"vvdyno-test-{os.getpid()}-{secrets.token_hex(4)}"
        s.bind("\0" + name)
        env_value = "@" + name
    s.settimeout(2.0)
    yield s, env_value
    s.close()


def test_messages_arrive(receiver):
    sock, env_value = receiver
    n = SdNotifier({"NOTIFY_SOCKET": env_value})
    assert n.enabled
    assert n.ready()
    assert sock.recv(4096) == b"READY=1"
    assert n.status("RUNNING\ntick 5")
    assert sock.recv(4096) == b"STATUS=RUNNING tick 5"
    assert n.watchdog()
    assert sock.recv(4096) == b"WATCHDOG=1"
    assert n.ready("armed")
    assert sock.recv(4096) == b"READY=1\nSTATUS=armed"
    assert n.stopping()
    assert sock.recv(4096) == b"STOPPING=1"
    assert n.sent == 5 and n.errors == 0
    n.close()
    assert not n.notify("READY=1")


def test_socket_opened_once(receiver):
    sock, env_value = receiver
    n = SdNotifier({"NOTIFY_SOCKET": env_value})
    first = n._sock
    for _ in range(10):
        n.watchdog()
    assert n._sock is first
    assert [sock.recv(64) for _ in range(10)] == [b"WATCHDOG=1"] * 10


def test_noop_without_notify_socket():
    n = SdNotifier({})
    assert not n.enabled
    assert n.ready() is False and n.watchdog() is False and n.status("x") is False and n.stopping() is False
    assert n.watchdog_interval_s() is None


def test_receiver_gone_is_counted_not_raised(tmp_path):
    n = SdNotifier({"NOTIFY_SOCKET": str(tmp_path / "nobody-listens")})
    assert n.enabled
    assert n.watchdog() is False
    assert n.errors == 1 and n.last_error


def test_full_receiver_never_blocks(tmp_path):
    addr = str(tmp_path / "full.sock")
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(addr)
    try:
        n = SdNotifier({"NOTIFY_SOCKET": addr})
        t0 = time.monotonic()
        for _ in range(5000):  # never read: the receive queue fills (max_dgram_qlen ~ 512)
            n.watchdog()
        assert time.monotonic() - t0 < 2.0
        assert n.errors > 0 and n.sent > 0 and n.sent + n.errors == 5000
    finally:
        s.close()


def test_watchdog_interval():
    pid = os.getpid()
    assert watchdog_interval_s({"WATCHDOG_USEC": "2000000"}) == 2.0
    assert watchdog_interval_s({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": str(pid)}) == 2.0
    assert watchdog_interval_s({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": str(pid + 1)}) is None
    assert watchdog_interval_s({"WATCHDOG_USEC": "0"}) is None
    assert watchdog_interval_s({"WATCHDOG_USEC": "abc"}) is None
    assert watchdog_interval_s({}) is None
    assert SdNotifier({"WATCHDOG_USEC": "500000"}).watchdog_interval_s() == 0.5


def test_parse_address():
    assert parse_notify_address("@foo") == b"\0foo"
    assert parse_notify_address("/run/systemd/notify") == "/run/systemd/notify"
    assert parse_notify_address("vsock:2:1234") is None
    assert parse_notify_address("") is None and parse_notify_address(None) is None


def test_unset_environment(receiver, monkeypatch):
    _, env_value = receiver
    monkeypatch.setenv("NOTIFY_SOCKET", env_value)
    monkeypatch.setenv("WATCHDOG_USEC", "1000000")
    n = SdNotifier(unset_environment=True)
    assert n.enabled and n.watchdog_interval_s() == 1.0
    assert "NOTIFY_SOCKET" not in os.environ and "WATCHDOG_USEC" not in os.environ
    n.close()
