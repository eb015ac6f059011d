"""python-can-remote hub on 127.0.0.1: two OS processes exchange frames through it."""

import json
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

from vvdyno_rt.bus.catalogue import KIND_CELL, KIND_CONTROL_REQUEST, KIND_DYNO_COMMAND

from vvdyno_rt.bus.codec import Codec

from vvdyno_rt.bus.rx import drain
from vvdyno_rt.bus.config import CanConfig
from vvdyno_rt.bus.factory import close_bus, open_bus
from vvdyno_rt.bus.hub import CanHub, can_hub

N = 500
REPO = Path(__file__).resolve().parents[1]

CHILD = r'''
import json, sys, time
from vvdyno_rt.bus.codec import Codec
from vvdyno_rt.bus.rx import drain
from vvdyno_rt.bus.catalogue import KIND_DYNO_COMMAND, KIND_CELL
from vvdyno_rt.bus.config import CanConfig
from vvdyno_rt.bus.factory import open_bus, close_bus
url, n = sys.argv[1], int(sys.argv[2])
cfg = CanConfig(interface="remote", channel=url)
bus = open_bus(cfg)
tx, rx = Codec(cfg), Codec(cfg)
got, own = [], 0
def handle(m):
    global own
    f = rx.check(m)
    if f is not None and f.kind == KIND_DYNO_COMMAND:
        got.append(f.values.u)
    elif f is not None and f.kind == KIND_CELL:
        own += 1
bus.send(tx.encode_control_request(True, False))          # "I am connected"
sent = 0
deadline = time.monotonic() + 30
t_next = time.monotonic()
while (sent < n or len(got) < n) and time.monotonic() < deadline:
    now = time.monotonic()
    if sent < n and now >= t_next:          # 1 ms period, late ticks are not caught up
        bus.send(tx.encode_torque_cell(sent * 0.01, sent * 0.5))
        sent += 1
        t_next = max(t_next + 0.001, now)
    drain(bus, handle, 64)
    time.sleep(0.0002)
time.sleep(0.2)
drain(bus, handle, 1000)
close_bus(bus)
print(json.dumps({"sent": sent, "got": got, "own": own, "rx": rx.rx_stats().as_dict()}))
'''


def test_hub_two_processes_500_frames_each_way_no_loss():
    with CanHub("twoproc") as url:
        assert url.startswith("ws://127.0.0.1:")
        cfg = CanConfig(interface="remote", channel=url)
        bus = open_bus(cfg)
        # the child's ControlRequest is only its "connected" marker here: received without authentication
        # (authenticated control is tested in test_bus_codec.py and test_twoproc.py)
        tx, rx = Codec(cfg), Codec(cfg.model_copy(update={"control_auth": False}))
        child = subprocess.Popen([sys.executable, "-c", CHILD, url, str(N)], cwd=REPO,
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            cells, echoed, ready = [], 0, False

            def handle(m):
                nonlocal echoed, ready
                f = rx.check(m)
                if f is None:
                    return
                if f.kind == KIND_CELL:
                    cells.append(f.values)
                elif f.kind == KIND_CONTROL_REQUEST:
                    ready = True
                elif f.kind == KIND_DYNO_COMMAND:
                    echoed += 1

            deadline = time.monotonic() + 30
            while not ready and time.monotonic() < deadline:
                drain(bus, handle, 64)
                time.sleep(0.001)
            assert ready, "child never connected"
            i, t_next = 0, time.monotonic()
            while (i < N or len(cells) < N) and time.monotonic() < deadline:
                now = time.monotonic()
                if i < N and now >= t_next:  # 1 ms period like the daemon, no catch-up bursts
                    bus.send(tx.encode_dyno_command(i / N, True))
                    i += 1
                    t_next = max(t_next + 0.001, now)
                drain(bus, handle, 64)
                time.sleep(0.0002)
            out, err = child.communicate(timeout=60)
            assert child.returncode == 0, err
            res = json.loads(out.strip().splitlines()[-1])
        finally:
            if child.poll() is None:
                child.kill()
                child.wait()
            close_bus(bus)
    # child -> parent: all 500 TorqueCell frames, in order, no loss, nothing rejected
    assert len(cells) == N, rx.rx_stats()
    assert [round(c.torque_nm / 0.5) for c in cells] == list(range(N))
    s = rx.rx_stats()
    assert s.rejected == 0 and s.lost_frames == 0
    # parent -> child: all 500 DynoCommand frames in order
    assert res["sent"] == N and len(res["got"]) == N, res["rx"]
    assert res["got"] == pytest.approx([i / N for i in range(N)], abs=1e-4)
    assert res["rx"]["rejected"] == 0 and res["rx"]["lost_frames"] == 0
    # python-can-remote does not echo a client's own frames back to it
    assert echoed == 0 and res["own"] == 0


def _pair(url, **kw):
    return (can.Bus(interface="remote", channel=url, ignore_config=True, **kw),
            can.Bus(interface="remote", channel=url, ignore_config=True))


def _recv_all(bus, t=0.3):
    out, end = [], time.monotonic() + t
    while time.monotonic() < end:
        m = bus.recv(0.05)
        if m is not None:
            out.append(m)
    return out


def test_hub_echo_only_on_request_and_client_disconnect():
    with can_hub("echo") as url:
        a, b = _pair(url)
        c = can.Bus(interface="remote", channel=url, ignore_config=True, receive_own_messages=True)
        try:
            a.send(can.Message(arbitration_id=0x100, data=b"a", is_extended_id=False))
            c.send(can.Message(arbitration_id=0x101, data=b"c", is_extended_id=False))
            ra, rb, rc = _recv_all(a), _recv_all(b), _recv_all(c)
            assert [m.arbitration_id for m in ra] == [0x101]  # no echo of a's own frame
            assert sorted(m.arbitration_id for m in rb) == [0x100, 0x101]
            assert sorted(m.arbitration_id for m in rc) == [0x100, 0x101]  # c asked for its echo
            # one client leaving does not disturb the others
            close_bus(c)
            a.send(can.Message(arbitration_id=0x102, data=b"x", is_extended_id=False))
            assert [m.arbitration_id for m in _recv_all(b)] == [0x102]
        finally:
            close_bus(a)
            close_bus(b)


def test_hub_server_gone():
    hub = CanHub("gone")
    url = hub.start()
    a = can.Bus(interface="remote", channel=url, ignore_config=True)
    b = open_bus(CanConfig(interface="remote", channel=url))
    pid = hub.pid
    hub.stop()
    assert not hub.running()
    with pytest.raises(Exception) as ei:  # raw python-can-remote: WebsocketClosed, not a CanError
        for _ in range(20):
            a.recv(0.1)
    assert type(ei.value).__name__ == "WebsocketClosed"
    with pytest.raises(can.CanOperationError, match="closed"):  # through open_bus: a CanError
        for _ in range(20):
            drain(b, lambda m: None)
            time.sleep(0.05)
    # sending: the first frame after the loss may vanish silently, then OSError (broken pipe)
    with pytest.raises(OSError):
        for _ in range(5):
            b.send(can.Message(arbitration_id=1, data=b"x", is_extended_id=False))
            time.sleep(0.05)
    close_bus(a)  # must not raise
    close_bus(b)
    with pytest.raises(Exception):
        open_bus(CanConfig(interface="remote", channel=url))
    # the server process is gone
    import os

    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)


def test_hub_refuses_non_loopback():
    with pytest.raises(ValueError, match="loopback"):
        CanHub("x", host="0.0.0.0")


def test_hub_exits_when_parent_dies(tmp_path):
    """A hub whose parent process dies stops by itself (no orphaned servers)."""
    script = (
        "import sys, time\n"
        "from vvdyno_rt.bus.hub import CanHub\n"
        "h = CanHub('orphan'); h.start(); print(h.pid, flush=True); time.sleep(60)\n"
    )
    parent = subprocess.Popen([sys.executable, "-c", script], cwd=REPO, stdout=subprocess.PIPE, text=True)
    try:
        hub_pid = int(parent.stdout.readline())
    finally:
        parent.kill()
        parent.wait()
    import os

    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        try:
            os.kill(hub_pid, 0)
        except ProcessLookupError:
            break
        time.sleep(0.1)
    else:
        os.kill(hub_pid, 9)
        pytest.fail("hub outlived its parent")
