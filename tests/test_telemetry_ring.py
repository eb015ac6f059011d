"""Shared-memory SPSC rings: wraparound, overflow counting, attach semantics, cross-process order."""

from __future__ import annotations

import math
import multiprocessing as mp
import os
import subprocess
import sys
import threading
import time
from collections import deque
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vvdyno_rt.telemetry.rundb import SAMPLE_COLUMNS
from vvdyno_rt.telemetry.ring import (
    FLAG_ERROR,
    FLAG_EXTENDED,
    FLAG_REMOTE,
    FLAG_RX,
    EventRing,
    FrameRing,
    RingError,
    SampleRing,
)

ROOT = Path(__file__).resolve().parents[1]


def _env():
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH")) if p)
    return env


@pytest.fixture
def ring():
    r = SampleRing.create(3, capacity=8)
    yield r
    r.close()


def test_capacity_rounds_to_power_of_two():
    r = SampleRing.create(2, capacity=100)
    try:
        assert r.capacity == 128 and r.nfields == 2 and r.record_size == 16
    finally:
        r.close()


def test_wraparound_keeps_order(ring):
    seq, got = 0, []
    for chunk in [3, 5, 8, 1, 7, 2, 8, 6] * 20:
        for _ in range(chunk):
            assert ring.push((seq, seq * 0.5, -seq))
            seq += 1
        rows = ring.pop_batch(chunk)
        assert rows.shape == (chunk, 3)
        got.extend(rows[:, 0].tolist())
        assert np.array_equal(rows[:, 1], rows[:, 0] * 0.5)
    assert got == list(range(seq))
    assert ring.overflows == 0 and ring.produced == ring.consumed == seq


def test_overflow_drops_newest_and_counts(ring):
    results = [ring.push((i, 0.0, 0.0)) for i in range(20)]
    assert results == [True] * 8 + [False] * 12
    assert ring.overflows == 12 and ring.pending() == 8
    rows = ring.pop_batch(100)
    assert rows[:, 0].tolist() == list(range(8))
    assert ring.push((99, 0, 0)) and ring.pop_batch()[0, 0] == 99  # space again after the pop


def test_nan_roundtrip(ring):
    ring.push((1, math.nan, math.inf))
    row = ring.pop_batch()[0]
    assert row[0] == 1 and math.isnan(row[1]) and row[2] == math.inf


def test_empty_pop(ring):
    assert ring.pop_batch().shape == (0, 3)


@settings(max_examples=100, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 20), st.integers(0, 20)), max_size=40))
def test_property_against_model(ops):
    r = SampleRing.create(1, capacity=8)
    try:
        model: deque[int] = deque()
        seq = drops = 0
        for n_push, n_pop in ops:
            for _ in range(n_push):
                ok = r.push((seq,))
                assert ok == (len(model) < 8)
                if ok:
                    model.append(seq)
                else:
                    drops += 1
                seq += 1
            got = r.pop_batch(n_pop)[:, 0].tolist()
            assert got == [model.popleft() for _ in range(min(n_pop, len(got)))]
            assert len(got) == min(n_pop, len(got) + len(model))
        assert r.overflows == drops
    finally:
        r.close()


def test_attach_by_name_and_consumer_attaching_late():
    prod = SampleRing.create(2, capacity=16)
    try:
        for i in range(5):
            prod.push((i, i))
        cons = SampleRing.attach(prod.name)
        assert not cons.owner and cons.nfields == 2 and cons.capacity == 16
        assert cons.pop_batch()[:, 0].tolist() == [0, 1, 2, 3, 4]
        prod.push((5, 5))
        assert cons.pop_batch()[:, 0].tolist() == [5]
        assert prod.consumed == 6
        cons.close()  # a non-owner close does not unlink
        again = SampleRing.attach(prod.name)
        again.close()
    finally:
        prod.close()
    with pytest.raises(FileNotFoundError):
        SampleRing.attach(prod.name)


def test_attach_waits_for_creation():
    name = f"vvdtest_{os.getpid()}_late"
    made = []
    t = threading.Timer(0.1, lambda: made.append(SampleRing.create(1, 4, name=name)))
    t.start()
    r = SampleRing.attach(name, timeout_s=3.0)
    t.join()
    r.close()
    made[0].close()


def test_attach_wrong_kind_and_missing():
    f = FrameRing.create(8)
    try:
        with pytest.raises(RingError):
            SampleRing.attach(f.name)
    finally:
        f.close()
    with pytest.raises(FileNotFoundError):
        SampleRing.attach("vvd_does_not_exist", timeout_s=0.05)


def test_frame_ring_roundtrip():
    can = pytest.importorskip("can")
    f = FrameRing.create(8)
    try:
        f.push(1.25, 0x7FF, FLAG_RX, 3, b"\x01\x02\x03")
        f.push(1.5, 0x1ABCDEF0, FLAG_EXTENDED, 8, bytes(range(8)))
        f.push(1.75, 0x10, FLAG_REMOTE | FLAG_RX, 4, b"")
        f.push(2.0, 0x20000080, FLAG_ERROR | FLAG_EXTENDED | FLAG_RX, 8, b"\0\0\0\0\0\0\0\x10")
        m = can.Message(timestamp=3.0, arbitration_id=0x123, is_extended_id=False, data=bytearray(b"ab"), is_rx=False)
        f.push_message(m)
        rows = f.pop_batch()
        assert rows[0] == (1.25, 0x7FF, FLAG_RX, 3, b"\x01\x02\x03")
        assert rows[1] == (1.5, 0x1ABCDEF0, FLAG_EXTENDED, 8, bytes(range(8)))
        assert rows[4] == (3.0, 0x123, 0, 2, b"ab")
        msgs = [FrameRing.to_message(r) for r in rows]
        assert msgs[2].is_remote_frame and msgs[2].dlc == 4 and msgs[2].is_rx
        assert msgs[3].is_error_frame and msgs[3].is_extended_id
        assert msgs[4].equals(m, timestamp_delta=None, check_direction=True)
        t0 = time.time()
        f.push_message(can.Message(arbitration_id=0x55, is_extended_id=False, data=b"x"), is_rx=False)
        (row,) = f.pop_batch()
        assert abs(row[0] - t0) < 5.0 and row[2] == 0  # unset TX timestamp -> wall clock
    finally:
        f.close()


def test_event_ring_roundtrip_truncation_overflow():
    e = EventRing.create(capacity=4, slot_bytes=256)
    try:
        assert e.push(1.0, "info", "state", {"from": "READY", "to": "RUNNING"})
        assert e.push(2.0, "error", "fault", {"blob": "x" * 5000})
        assert e.push(3.0, "info", "np", {"v": np.float64(1.5)})  # non-JSON types -> str
        assert e.push(4.0, "info", "none")
        assert not e.push(5.0, "info", "dropped") and e.overflows == 1
        ev = e.pop_batch()
        assert ev[0] == (1.0, "info", "state", {"from": "READY", "to": "RUNNING"})
        assert ev[1][:3] == (2.0, "error", "fault") and ev[1][3]["truncated"] is True
        assert ev[2][3] == {"v": 1.5} or ev[2][3] == {"v": "1.5"}
        assert ev[3] == (4.0, "info", "none", {})
    finally:
        e.close()


_PRODUCER = """
import sys, time
from vvdyno_rt.telemetry.ring import SampleRing
r = SampleRing.attach(sys.argv[1], timeout_s=5)
r.claim_producer()
n = int(sys.argv[2]); nf = r.nfields
rest = (1.0,) * (nf - 1)
push = r.push
ok = 0
for i in range(n):
    ok += push((float(i),) + rest)
    if i % 2000 == 0:
        time.sleep(0.0005)   # like a real loop: not one tight burst
r.mark_closed()
print(ok, flush=True)
r.close()
"""


@pytest.mark.parametrize("consumer_sleep_s", [0.001, 0.02], ids=["keeps-up", "slow-consumer"])
def test_cross_process_100k_in_order(consumer_sleep_s):
    n = 100_000
    ring = SampleRing.create(len(SAMPLE_COLUMNS), capacity=4096)
    try:
        child = subprocess.Popen(
            [sys.executable, "-c", _PRODUCER, ring.name, str(n)],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=_env(), text=True,
        )  # fmt: skip
        got = []
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            rows = ring.pop_batch(2048)
            if len(rows):
                got.append(rows[:, 0].copy())
            elif ring.producer_closed and ring.pending() == 0:
                break
            else:
                time.sleep(consumer_sleep_s)
        out, err = child.communicate(timeout=30)
        assert child.returncode == 0, err
        seq = np.concatenate(got) if got else np.zeros(0)
        assert len(seq) > 0 and np.all(np.diff(seq) > 0)  # in order, no duplicates
        assert seq[0] == 0
        pushed_ok = int(out.split()[0])
        assert len(seq) == pushed_ok
        assert ring.overflows == n - len(seq)  # every record is either received or counted as dropped
        assert ring.produced == len(seq)
        if consumer_sleep_s >= 0.02:  # 4096 slots, 20 ms naps: the producer must have dropped some
            assert ring.overflows > 0
        assert "resource_tracker" not in err and "leaked" not in err, err
        SampleRing.attach(ring.name).close()  # the child's exit did not unlink the creator's segment
    finally:
        ring.close()


def _spawn_consumer(name, q):
    r = SampleRing.attach(name)
    q.put(r.pop_batch()[:, 0].tolist())
    r.close()


def test_spawned_consumer_does_not_unlink_creators_segment():
    ring = SampleRing.create(1, capacity=8)
    try:
        for i in range(3):
            ring.push((i,))
        ctx = mp.get_context("spawn")
        q = ctx.Queue()
        p = ctx.Process(target=_spawn_consumer, args=(ring.name, q))
        p.start()
        assert q.get(timeout=20) == [0, 1, 2]
        p.join(20)
        assert p.exitcode == 0
        SampleRing.attach(ring.name).close()
        assert ring.consumed == 3
    finally:
        ring.close()
