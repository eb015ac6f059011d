"""Logger process end to end: rings -> sqlite run database + raw CAN log read back by python-can."""

from __future__ import annotations

import math
import os
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

can = pytest.importorskip("can")

from vvdyno_rt.telemetry.rundb import SAMPLE_COLUMNS, read_events, read_meta, read_samples  # noqa: E402
from vvdyno_rt.telemetry.logger import LoggerProcess, run_logger  # noqa: E402
from vvdyno_rt.telemetry.ring import EventRing, SampleRing  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
NF = len(SAMPLE_COLUMNS)
TRUTH = ("w_true_rad_s", "t_veh_true_nm", "t_dyno_true_nm", "v_cycle_mps")


def sample(i: int, truth: bool = False) -> tuple:
    vals = {c: float(i) * 0.001 + k for k, c in enumerate(SAMPLE_COLUMNS)}
    vals.update(tick=i, t_s=i * 0.001, state=2, flags=i % 4)
    if not truth:
        vals.update({c: math.nan for c in TRUTH})
    return tuple(vals[c] for c in SAMPLE_COLUMNS)


def frames(n: int) -> list:
    out = []
    t0 = round(time.time(), 3)
    for i in range(n):
        kind = i % 5
        out.append(
            can.Message(
                timestamp=t0 + i * 0.001,  # SocketCAN stamps: CLOCK_REALTIME
                arbitration_id=(0x1ABCDE00 + i) if kind == 1 else 0x100 + (i % 7),
                is_extended_id=kind == 1,
                is_remote_frame=kind == 2,
                is_error_frame=kind == 3,
                is_rx=bool(i % 2),
                dlc=(i % 9) if kind != 3 else 8,
                data=None if kind == 2 else bytes((i + k) % 256 for k in range(i % 9 if kind != 3 else 8)),
            )
        )
    return out


@pytest.mark.parametrize("suffix", [".blf", ".asc"])
def test_end_to_end_db_and_raw_log(tmp_path, suffix):
    db, raw = tmp_path / "run.db", tmp_path / f"raw{suffix}"
    sent = frames(300)
    with LoggerProcess(db, {"mode": "sim", "config": {"k": 1}}, raw, commit_interval_s=0.05) as lp:
        assert lp.event(0.0, "info", "rt_setup", {"granted": ["gc_freeze"]})
        for i in range(3000):
            assert lp.push_sample(sample(i, truth=i % 2 == 0))
        for m in sent:
            assert lp.push_frame(m)
        time.sleep(0.2)  # some batches go out while running, the rest in the final drain
        assert lp.is_alive()
        for i in range(3000, 4000):
            lp.push_sample(sample(i))
        lp.event(4.0, "warning", "fault", {"why": "overspeed", "w": 123.4})
    summary = lp.summary
    assert summary["samples"] == 4000 and summary["frames"] == 300 and summary["events"] == 2
    assert summary["ring_overflows"] == {"samples": 0, "frames": 0, "events": 0}
    assert summary["stop_reason"] == "stop" and lp.returncode == 0

    s = read_samples(db)
    assert s["tick"].tolist() == list(range(4000))
    for i in (0, 1, 2999, 3999):
        exp = sample(i, truth=i % 2 == 0 and i < 3000)
        for c, v in zip(SAMPLE_COLUMNS, exp):
            got = s[c][i]
            assert (math.isnan(v) and math.isnan(got)) or got == pytest.approx(v), (i, c)
    con = sqlite3.connect(db)
    assert con.execute("SELECT typeof(tick), typeof(state), typeof(v_cycle_mps) FROM samples WHERE tick=1").fetchone() == (
        "integer", "integer", "null",
    )  # fmt: skip
    con.close()
    meta = read_meta(db)
    assert meta["mode"] == "sim" and meta["config"] == '{"k": 1}'
    assert meta["ring_overflows"] == '{"events": 0, "frames": 0, "samples": 0}'
    ev = read_events(db)
    assert [e[2] for e in ev] == ["rt_setup", "fault"] and ev[1][3] == {"why": "overspeed", "w": 123.4}

    back = list(can.LogReader(str(raw)))
    assert len(back) == len(sent)
    for a, b in zip(sent, back):
        if a.is_error_frame:  # BLF/ASC writers keep only "an error frame" (no SocketCAN error class id/data)
            assert b.is_error_frame
            continue
        assert (b.arbitration_id, b.is_extended_id, b.is_remote_frame, b.is_error_frame, b.is_rx, b.dlc) == (
            a.arbitration_id, a.is_extended_id, a.is_remote_frame, a.is_error_frame, a.is_rx, a.dlc,
        ), (a, b)  # fmt: skip
        if not a.is_remote_frame:
            assert bytes(b.data) == bytes(a.data), (a, b)
    if suffix == ".blf":  # BLF keeps absolute time (ns offsets from a ms-resolution start)
        assert all(abs(b.timestamp - a.timestamp) < 2e-3 for a, b in zip(sent, back))
    else:  # ASC reads back relative timestamps
        t0a, t0b = sent[0].timestamp, back[0].timestamp
        assert all(abs((b.timestamp - t0b) - (a.timestamp - t0a)) < 1e-5 for a, b in zip(sent, back))
    assert not (Path("/dev/shm") / lp.samples.name).exists()  # rings unlinked by their creator


def test_overflow_recorded_in_meta(tmp_path):
    db = tmp_path / "run.db"
    lp = LoggerProcess(db, {}, None, sample_capacity=64)
    try:
        for i in range(100):  # before start: the ring is full after 64
            lp.push_sample(sample(i))
        lp.start()
    finally:
        summary = lp.stop()
    assert summary["ring_overflows"]["samples"] == 36
    assert read_meta(db)["ring_overflows"] == '{"events": 0, "samples": 36}'
    assert read_samples(db)["tick"].tolist() == list(range(64))


def test_wait_ready_reports_an_uncreatable_database_and_a_created_one(tmp_path):
    lp = LoggerProcess("/proc/vvdyno-no-such-dir/run.db")  # /proc refuses even root
    lp.start()
    why = lp.wait_ready(30.0)
    lp.stop(timeout=5)
    assert why is not None and "No such file" in why, why
    ok = LoggerProcess(tmp_path / "run.db", {"mode": "t"})
    ok.start()
    assert ok.wait_ready(30.0) is None
    assert read_meta(tmp_path / "run.db")["mode"] == "t"  # meta is in before the daemon goes on
    ok.stop()


def test_stop_is_prompt(tmp_path):
    lp = LoggerProcess(tmp_path / "run.db")
    lp.start()
    time.sleep(0.5)
    t0 = time.monotonic()
    assert lp.stop(timeout=10)["stop_reason"] == "stop"
    assert time.monotonic() - t0 < 2.0


_DYING_PRODUCER = """
import os, signal, sys, time
from pathlib import Path
from vvdyno_rt.telemetry.logger import LoggerProcess
from vvdyno_rt.telemetry.rundb import SAMPLE_COLUMNS
db = Path(sys.argv[1])
lp = LoggerProcess(db, {"mode": "crash-test"})
lp.start()
t0 = time.monotonic()
while not db.exists() and time.monotonic() - t0 < 10:  # the logger has attached and opened the DB
    time.sleep(0.01)
n = len(SAMPLE_COLUMNS)
for i in range(2000):
    lp.push_sample((i,) + (0.5,) * (n - 1))
lp.event(1.0, "info", "last_words")
os.kill(os.getpid(), signal.SIGKILL)   # no stop(), no cleanup
"""


def test_producer_death_drains_and_closes_db(tmp_path):
    db = tmp_path / "run.db"
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH")) if p)
    cp = subprocess.run([sys.executable, "-c", _DYING_PRODUCER, str(db)], env=env, capture_output=True, timeout=30)
    assert cp.returncode == -9
    deadline = time.monotonic() + 60  # a bound for a step that never happens, not a timing claim
    meta = {}
    while time.monotonic() < deadline:
        try:
            meta = read_meta(db)
        except sqlite3.Error:
            pass
        if "logger_stats" in meta:
            break
        time.sleep(0.05)
    assert '"stop_reason": "eof"' in meta["logger_stats"], meta
    # the daemon could not say how its run ended: the logger does
    assert meta["outcome"] == "killed: the daemon died without stopping (eof); 2000 samples recorded", meta
    assert read_samples(db)["tick"].tolist() == list(range(2000))
    assert [e[2] for e in read_events(db)] == ["last_words"]


class _Flag:
    def __init__(self):
        self.v = False

    def set(self):
        self.v = True

    def __call__(self):
        return self.v


@pytest.mark.parametrize("kind", ["event", "pipe", "callable"])
def test_run_logger_in_thread(tmp_path, kind):
    import multiprocessing as mp

    samples = SampleRing.create(NF, 1024)
    events = EventRing.create(16)
    if kind == "event":
        stop = setter = threading.Event()
    elif kind == "pipe":
        stop, parent = mp.Pipe(duplex=False)
        setter = type("S", (), {"set": lambda self: parent.send("stop")})()
    else:
        stop = setter = _Flag()
    result = {}
    t = threading.Thread(
        target=lambda: result.update(
            run_logger(samples.name, None, tmp_path / "t.db", {"mode": "thread"}, None, stop,
                       event_ring_name=events.name, commit_interval_s=0.01)  # fmt: skip
        )
    )
    try:
        t.start()
        for i in range(500):
            samples.push(sample(i))
        events.push(0.5, "info", "hello", {"a": [1, 2]})
        time.sleep(0.1)
        setter.set()
        t.join(10)
        assert result["samples"] == 500 and result["events"] == 1 and result["stop_reason"] == "stop"
        assert len(read_samples(tmp_path / "t.db")["tick"]) == 500
        assert read_events(tmp_path / "t.db")[0][3] == {"a": [1, 2]}
    finally:
        if t.is_alive():
            setter.set()
            t.join(10)
        samples.close()
        events.close()


def test_bad_raw_log_suffix_is_an_event_not_a_crash(tmp_path):
    lp = LoggerProcess(tmp_path / "run.db", raw_log_path=tmp_path / "raw.unknownsuffix")
    lp.start()
    lp.push_frame(can.Message(arbitration_id=1, data=b"\x01"))
    summary = lp.stop()
    assert summary is not None and summary["frames"] == 1
    ev = read_events(tmp_path / "run.db")
    assert ev and ev[0][2] == "raw_can_log_failed"


def test_logger_crash_does_not_break_the_rt_side(tmp_path):
    import signal

    lp = LoggerProcess(tmp_path / "run.db", sample_capacity=16)
    lp.start()
    os.kill(lp.pid, signal.SIGKILL)
    lp._proc.wait(10)
    assert not lp.is_alive()
    for i in range(100):  # the RT loop keeps pushing: records are dropped and counted, nothing blocks
        lp.push_sample(sample(i))
    assert lp.samples.overflows == 100 - 16
    assert lp.stop(timeout=5) is None  # no summary from a dead logger, and no exception
    assert lp.push_sample(sample(0)) is False and lp.event(0.0, "info", "late") is False
