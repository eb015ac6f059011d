"""Smoke tests for real SocketCAN on vcan0, plus unit tests of the vcan harness's decision logic.

The ``vcan`` tests run natively where the kernel has vcan, else inside the QEMU guest (see
tests/harness/vcan_guest.py); the same code runs either way. Inside the guest Python is ~20x slower
than on the host, so timeouts are generous and every exchange is lockstep (no fixed sleeps).
"""
from __future__ import annotations

import gzip
import os
import shutil
import socket
import statistics
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest

from harness import vcan_guest as vg

can = pytest.importorskip("can")

TIMEOUT = 30.0  # per frame; generous for the emulated guest


def _recv(bus, pred, timeout: float = TIMEOUT):
    """Next frame satisfying ``pred`` (error frames and others are skipped), or fail."""
    end = time.monotonic() + timeout
    while (left := end - time.monotonic()) > 0:
        m = bus.recv(timeout=left)
        if m is not None and not m.is_error_frame and pred(m):
            return m
    pytest.fail(f"no matching frame within {timeout} s")


def _bus(channel: str, ids: list[int] | None = None, **kw):
    filters = [{"can_id": i, "can_mask": 0x1FFFFFFF if i > 0x7FF else 0x7FF, "extended": i > 0x7FF}
               for i in ids] if ids else None
    return can.Bus(interface="socketcan", channel=channel, can_filters=filters, **kw)


# ---------------------------------------------------------------------------------------------------
# vcan tests (native or in the guest)
# ---------------------------------------------------------------------------------------------------

@pytest.mark.vcan
def test_two_buses_send_and_receive(vcan_channel):
    with _bus(vcan_channel, [0x123, 0x1ABCDE0]) as a, _bus(vcan_channel, [0x124]) as b:
        a.send(can.Message(arbitration_id=0x124, data=b"\x01\x02\x03", is_extended_id=False))
        got = _recv(b, lambda m: m.arbitration_id == 0x124)
        assert bytes(got.data) == b"\x01\x02\x03" and not got.is_extended_id
        assert got.channel == vcan_channel

        b.send(can.Message(arbitration_id=0x1ABCDE0, data=bytes(range(8)), is_extended_id=True))
        got = _recv(a, lambda m: m.arbitration_id == 0x1ABCDE0)
        assert got.is_extended_id and bytes(got.data) == bytes(range(8)) and got.dlc == 8
        # kernel filters: 0x555 passes neither a's filter, so the next frame a sees is 0x123
        b.send(can.Message(arbitration_id=0x555, data=b"\xff", is_extended_id=False))
        b.send(can.Message(arbitration_id=0x123, data=b"\xaa", is_extended_id=False))
        got = _recv(a, lambda m: True)
        assert (got.arbitration_id, bytes(got.data)) == (0x123, b"\xaa")


ECHO_SCRIPT = textwrap.dedent("""
    import sys, can
    ch, ping, pong, ready, stop = sys.argv[1], *(int(x, 16) for x in sys.argv[2:6])
    f = [{"can_id": ping, "can_mask": 0x7FF}, {"can_id": stop, "can_mask": 0x7FF}]
    n = 0
    with can.Bus(interface="socketcan", channel=ch, can_filters=f) as bus:
        bus.send(can.Message(arbitration_id=ready, is_extended_id=False))
        while True:
            m = bus.recv(timeout=120)
            if m is None:
                sys.exit("echo: timed out waiting for a frame")
            if m.is_error_frame:
                continue
            if m.arbitration_id == stop:
                break
            bus.send(can.Message(arbitration_id=pong, data=m.data, is_extended_id=False))
            n += 1
    print(f"echoed {n}")
""")


@pytest.mark.vcan
def test_two_processes_ping_echo_200_frames(vcan_channel):
    ping, pong, ready, stop = 0x2A0, 0x2A1, 0x2A2, 0x2A3
    n = 200
    with _bus(vcan_channel, [pong, ready]) as bus:
        echo = subprocess.Popen(
            [sys.executable, "-c", ECHO_SCRIPT, vcan_channel, *(f"{i:x}" for i in (ping, pong, ready, stop))],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            _recv(bus, lambda m: m.arbitration_id == ready, timeout=180)  # interpreter start in the guest
            lost, rtts = 0, []
            for i in range(n):
                payload = i.to_bytes(4, "little") + os.urandom(4)
                t0 = time.perf_counter()
                bus.send(can.Message(arbitration_id=ping, data=payload, is_extended_id=False))
                m = bus.recv(timeout=TIMEOUT)
                while m is not None and (m.is_error_frame or m.arbitration_id != pong):
                    m = bus.recv(timeout=TIMEOUT)
                if m is None or bytes(m.data) != payload:
                    lost += 1
                    continue
                rtts.append(time.perf_counter() - t0)
            bus.send(can.Message(arbitration_id=stop, is_extended_id=False))
            out, err = echo.communicate(timeout=120)
        finally:
            if echo.poll() is None:
                echo.kill()
                echo.wait()
    assert echo.returncode == 0, err
    assert lost == 0 and out.strip() == f"echoed {n}"
    med, p99 = statistics.median(rtts), sorted(rtts)[int(0.99 * len(rtts)) - 1]
    print(f"ping/echo round trip over {vcan_channel}: median {med * 1e6:.0f} us, p99 {p99 * 1e6:.0f} us")


def _need(tool: str) -> str:
    path = shutil.which(tool)
    if path is None:
        pytest.skip(f"{tool} not installed (can-utils; tests/harness/install-guest-deps.sh)")
    return path


@pytest.mark.vcan
def test_cansend_received_by_python_can(vcan_channel):
    cansend = _need("cansend")
    with _bus(vcan_channel, [0x123]) as bus:
        subprocess.run([cansend, vcan_channel, "123#DEADBEEF"], check=True, timeout=60)
        m = _recv(bus, lambda m: m.arbitration_id == 0x123)
    assert bytes(m.data) == bytes.fromhex("DEADBEEF") and m.dlc == 4 and not m.is_extended_id


@pytest.mark.vcan
def test_candump_log_of_python_can_frames_parses_back(vcan_channel, tmp_path):
    candump = _need("candump")
    sync_id = 0x7F0
    sent = [
        can.Message(arbitration_id=0x301, data=b"\x11\x22\x33", is_extended_id=False),
        can.Message(arbitration_id=0x1234567, data=bytes(range(8)), is_extended_id=True),
        can.Message(arbitration_id=0x302, data=b"", is_extended_id=False),
        can.Message(arbitration_id=0x303, is_remote_frame=True, dlc=2, is_extended_id=False),
        can.Message(arbitration_id=0x304, data=bytes(range(12)), is_fd=True, bitrate_switch=True,
                    is_extended_id=False),
    ]
    proc = subprocess.Popen([candump, "-L", vcan_channel], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, bufsize=1)
    lines: list[str] = []
    seen_sync = threading.Event()

    def reader():
        for line in proc.stdout:
            lines.append(line)
            if f" {sync_id:03X}#" in line:
                seen_sync.set()

    t = threading.Thread(target=reader, daemon=True)
    t.start()
    try:
        with _bus(vcan_channel, fd=True) as bus:
            # candump has no "ready" signal: send a sync frame until it shows up in its output
            deadline = time.monotonic() + 120
            while not seen_sync.wait(0.2):
                assert proc.poll() is None, proc.stderr.read()
                assert time.monotonic() < deadline, "candump never printed the sync frame"
                bus.send(can.Message(arbitration_id=sync_id, is_extended_id=False))
            for m in sent:
                bus.send(m)
            deadline = time.monotonic() + 60
            while sum(f" {m.arbitration_id:0{8 if m.is_extended_id else 3}X}#" in "".join(lines)
                      for m in sent) < len(sent):
                assert time.monotonic() < deadline, f"candump output incomplete: {lines}"
                time.sleep(0.05)
    finally:
        proc.terminate()
        proc.wait(30)
    t.join(10)
    log = tmp_path / "capture.log"
    log.write_text("".join(lines))
    got = [m for m in can.LogReader(str(log)) if m.arbitration_id != sync_id]
    assert len(got) == len(sent), lines
    for g, s in zip(got, sent):
        assert g.channel == vcan_channel
        assert (g.arbitration_id, g.is_extended_id, g.is_remote_frame, g.is_fd) == \
               (s.arbitration_id, s.is_extended_id, s.is_remote_frame, s.is_fd), (g, s)
        if s.is_remote_frame:
            assert g.dlc == s.dlc
        else:
            assert bytes(g.data) == bytes(s.data)
        if s.is_fd:
            assert g.bitrate_switch
        assert g.timestamp > 1e9  # candump -L: absolute kernel timestamps


@pytest.mark.vcan
def test_guest_environment_basics(vcan_channel, tmp_path):
    """What the harness promises inside the guest (and what a native host has anyway): lo up, a
    writable /tmp, POSIX shared memory in /dev/shm across processes."""
    from multiprocessing import shared_memory

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        s.settimeout(10)
        s.sendto(b"hi", s.getsockname())
        assert s.recvfrom(16)[0] == b"hi"
    (tmp_path / "x").write_text("ok")
    assert Path("/dev/shm").is_dir()
    shm = shared_memory.SharedMemory(create=True, size=64)
    try:
        shm.buf[:5] = b"hello"
        code = ("from multiprocessing import shared_memory as s, resource_tracker as r; import sys; "
                "m = s.SharedMemory(sys.argv[1]); r.unregister(m._name, 'shared_memory'); "
                "print(bytes(m.buf[:5]).decode()); m.close()")
        out = subprocess.run([sys.executable, "-c", code, shm.name], capture_output=True, text=True,
                             timeout=120, check=True).stdout
        assert out.strip() == "hello"
    finally:
        shm.close()
        shm.unlink()
    assert vg._iface_up(vcan_channel) is True


# ---------------------------------------------------------------------------------------------------
# The harness itself (plain unit tests, run anywhere)
# ---------------------------------------------------------------------------------------------------

K = vg.KernelInfo("6.1.0-58-amd64", Path("/k"), Path("/k/vmlinuz"), Path("/k/mod"))
GUEST_OK = vg.GuestProbe("/usr/bin/qemu-system-x86_64", K, "/bin/busybox", [])
NO_CAN = vg.NativeProbe(False, "kernel lacks CAN")


def test_decide_native_when_vcan0_is_up():
    d = vg.decide(vg.NativeProbe(True, "vcan0 is up"), None)
    assert d.mode == "native" and "vcan0 is up" in d.reason


def test_decide_guest_when_kernel_lacks_can_and_guest_is_ready():
    d = vg.decide(NO_CAN, GUEST_OK)
    assert d.mode == "guest"
    assert "kernel lacks CAN" in d.reason and "6.1.0-58-amd64" in d.reason


def test_decide_skip_names_what_is_missing_and_how_to_fix():
    d = vg.decide(NO_CAN, vg.GuestProbe(None, None, None, ["qemu-system-x86_64 not installed"]))
    assert d.mode == "skip"
    assert d.reason.startswith("no vcan: kernel lacks CAN and qemu-system-x86_64 not installed")
    assert "install-guest-deps.sh" in d.reason


def test_decide_forced_modes():
    native_ok = vg.NativeProbe(True, "vcan0 is up")
    assert vg.decide(native_ok, GUEST_OK, "guest").mode == "guest"  # e.g. to test the guest path
    assert vg.decide(native_ok, GUEST_OK, "skip").mode == "skip"
    assert vg.decide(NO_CAN, None, "native").mode == "native"
    assert vg.decide(native_ok, vg.GuestProbe(None, None, None, ["x"]), "guest").mode == "skip"
    assert vg.decide(native_ok, GUEST_OK, "bogus").mode == "skip"


def test_resolve_inside_guest_is_native_without_probing(monkeypatch):
    monkeypatch.setenv(vg.ENV_IN_GUEST, "1")
    monkeypatch.setattr(vg, "probe_native", lambda **kw: pytest.fail("probed"))
    assert vg.resolve()[0].mode == "native"


def test_cpio_newc_layout():
    blob = vg.cpio_newc([("init", 0o100755, b"#!/bin/sh\n", (0, 0)), ("dev", 0o040755, None, (0, 0)),
                         ("dev/console", 0o020600, None, (5, 1))])
    names, off = [], 0
    while True:
        hdr = blob[off:off + 110]
        assert hdr[:6] == b"070701"
        f = [int(hdr[6 + 8 * i: 14 + 8 * i], 16) for i in range(13)]
        size, namesize = f[6], f[11]
        name = blob[off + 110: off + 110 + namesize - 1].decode()
        off += 110 + namesize
        off += -off % 4
        data = blob[off: off + size]
        off += size + (-size % 4)
        if name == "TRAILER!!!":
            break
        names.append((name, f[1], data, (f[9], f[10])))
    assert names == [("init", 0o100755, b"#!/bin/sh\n", (0, 0)), ("dev", 0o040755, b"", (0, 0)),
                     ("dev/console", 0o020600, b"", (5, 1))]
    assert off == len(blob) and len(blob) % 4 == 0
    assert gzip.decompress(gzip.compress(blob)) == blob


def test_result_tail_reads_only_complete_lines(tmp_path):
    p = tmp_path / "r.jsonl"
    tail = vg.ResultTail(p)
    assert tail.poll() == []
    p.write_text('{"a": 1}\n{"b"')
    assert tail.poll() == [{"a": 1}]
    with open(p, "a") as f:
        f.write(': 2}\n')
    assert tail.poll() == [{"b": 2}]


def test_is_static_elf():
    assert not vg.is_static_elf(os.path.realpath(sys.executable))  # CPython is dynamically linked
    assert not vg.is_static_elf(__file__)
