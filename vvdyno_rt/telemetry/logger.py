"""The logger process: drains the telemetry rings into the run database and the raw CAN log.

The RT process never waits on the disk: it only copies records into shared-memory rings
(:mod:`vvdyno_rt.telemetry.ring`). This separate OS process (``python -m vvdyno_rt.telemetry.logger``,
started by :class:`LoggerProcess`) polls the rings, writes ``samples``/``events`` into
:class:`~vvdyno_rt.telemetry.rundb.RunDB` in batches (``executemany``, commit every ~200 ms), writes frames
through python-can's writers (``can.Logger(path)`` picks BLF/ASC/... by suffix), and at the end
records ``ring_overflows`` and ``logger_stats`` in ``meta``.

Events: a third ring of fixed-size JSON slots (:class:`~vvdyno_rt.telemetry.ring.EventRing`). Chosen
over a ``multiprocessing.Queue`` (a feeder thread in the RT process that takes the GIL to pickle and
write, plus a lock) and over a non-blocking pipe (a syscall per event, and message framing): the
ring costs one JSON encode and a memcpy, no syscall and no thread, drops-and-counts like the other
rings, and the logger already polls rings.

Control channel: the child's stdin. The parent writes one JSON config line, later ``stop\\n`` and
closes it. EOF without ``stop`` means the parent (the producer) died: the logger drains what is left
and closes the DB cleanly just the same. The child ignores SIGINT/SIGTERM so a Ctrl-C or systemd's
SIGTERM to the whole cgroup does not kill it before the RT process has stopped it (still,
``KillMode=mixed`` is the better unit setting). The summary comes back as one JSON line on the
child's original stdout; anything the child prints goes to stderr.
"""

from __future__ import annotations


if __name__ == "__main__":  # a process of its own: keep python-can from importing asammdf (~1 s, threads)
    import sys as _sys

    _sys.modules.setdefault("asammdf", None)

import json
import os
import select
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Mapping, Sequence

from vvdyno_rt.telemetry.rundb import SAMPLE_COLUMNS, RunDB
from vvdyno_rt.telemetry.ring import EventRing, FrameRing, SampleRing

__all__ = ["LoggerProcess", "run_logger"]

_POLL_S = 0.02
_BATCH = 8192


class _Stop:
    """Normalises the stop signal: an fd / file (``stop`` line or EOF), a multiprocessing
    Connection, an Event (``is_set``), or a callable returning True."""

    def __init__(self, stop):
        self.reason: str | None = None
        self._fd = None
        self._conn = None
        self._event = None
        self._fn = None
        if stop is None:
            self._fn = lambda: False
        elif isinstance(stop, int):
            self._fd = stop
        elif hasattr(stop, "recv") and hasattr(stop, "poll"):
            self._conn = stop
        elif hasattr(stop, "is_set"):
            self._event = stop
        elif hasattr(stop, "fileno"):
            self._fd = stop.fileno()
        elif callable(stop):
            self._fn = stop
        else:
            raise TypeError(f"unsupported stop signal {stop!r}")

    def wait(self, timeout: float) -> bool:
        """True once a stop was requested (sleeps up to ``timeout`` waiting for it)."""
        if self.reason is not None:
            return True
        if self._fd is not None:
            r, _, _ = select.select([self._fd], [], [], timeout)
            if r:
                try:
                    data = os.read(self._fd, 4096)
                except OSError:
                    data = b""
                if not data:
                    self.reason = "eof"  # parent gone (or closed without saying stop)
                elif b"stop" in data:
                    self.reason = "stop"
        elif self._conn is not None:
            try:
                if self._conn.poll(timeout):
                    self._conn.recv()
                    self.reason = "stop"
            except (EOFError, OSError):
                self.reason = "eof"
        elif self._event is not None:
            if self._event.wait(timeout):
                self.reason = "stop"
        else:
            if self._fn():
                self.reason = "stop"
            elif timeout > 0:
                time.sleep(timeout)
        return self.reason is not None


def run_logger(
    sample_ring_name: str,
    frame_ring_name: str | None,
    db_path: str | os.PathLike[str],
    meta: Mapping[str, object] | None,
    raw_log_path: str | os.PathLike[str] | None,
    stop,
    *,
    event_ring_name: str | None = None,
    commit_interval_s: float = 0.2,
    poll_s: float = _POLL_S,
    columns: Sequence[str] = SAMPLE_COLUMNS,
    attach_timeout_s: float = 5.0,
    log: Callable[..., None] | None = None,
    on_ready: Callable[[], None] | None = None,
) -> dict:
    """Drain the named rings into ``db_path`` (and ``raw_log_path``) until ``stop``; returns stats.

    Runs in the logger process (or a thread, in tests). After the stop (or when the producer is
    found dead) it drains everything left, writes ``ring_overflows`` and ``logger_stats`` to meta and
    closes the DB and the raw log."""
    log = log or (lambda *a, **k: None)
    stopper = _Stop(stop)
    samples = SampleRing.attach(sample_ring_name, attach_timeout_s)
    if samples.nfields != len(columns):
        samples.close()
        raise ValueError(f"sample ring has {samples.nfields} fields, schema has {len(columns)} columns")
    frames = FrameRing.attach(frame_ring_name, attach_timeout_s) if frame_ring_name else None
    events = EventRing.attach(event_ring_name, attach_timeout_s) if event_ring_name else None
    db = RunDB(db_path)
    can_log = None
    counts = {"samples": 0, "frames": 0, "events": 0, "commits": 0}
    try:
        for k, v in (meta or {}).items():
            db.set_meta(k, v)
        db.commit()
        if frames is not None and raw_log_path:
            try:
                import can

                can_log = can.Logger(str(raw_log_path))
            except Exception as ex:  # unknown suffix, missing extra (asammdf), bad path
                db.event(0.0, "error", "raw_can_log_failed", {"path": str(raw_log_path), "error": repr(ex)})
                log("raw_can_log_failed", path=str(raw_log_path), error=repr(ex))
        if on_ready is not None:  # the database exists and holds the run's meta: the daemon may go on
            on_ready()

        def drain_once() -> int:
            got = 0
            rows = samples.pop_batch(_BATCH)
            if len(rows):
                db.insert_samples(rows.tolist())  # NaN -> NULL, 3.0 -> 3 by column affinity
                counts["samples"] += len(rows)
                got += len(rows)
            if frames is not None:
                fr = frames.pop_batch(_BATCH)
                if fr:
                    if can_log is not None:
                        to_msg = FrameRing.to_message
                        for row in fr:
                            can_log.on_message_received(to_msg(row))
                    counts["frames"] += len(fr)
                    got += len(fr)
            if events is not None:
                for t_s, level, event, detail in events.pop_batch(_BATCH):
                    db.event(t_s, level, event, detail)
                    counts["events"] += 1
                    got += 1
            return got

        last_commit = time.monotonic()
        last_alive_check = last_commit
        reason = None
        while True:
            got = drain_once()
            now = time.monotonic()
            if now - last_commit >= commit_interval_s:
                db.commit()
                counts["commits"] += 1
                last_commit = now
            if stopper.wait(0.0 if got >= _BATCH else poll_s):
                reason = stopper.reason
                break
            if now - last_alive_check >= 0.5:
                last_alive_check = now
                if not samples.producer_alive():
                    reason = "producer_dead"
                    break
        while drain_once():  # the producer has stopped: take everything that is left
            pass
        overflows = {"samples": samples.overflows}
        if frames is not None:
            overflows["frames"] = frames.overflows
        if events is not None:
            overflows["events"] = events.overflows
        stats = dict(counts, stop_reason=reason)
        if reason in ("eof", "producer_dead"):
            # the daemon went away without stopping us (SIGKILL, a crash): it will not write how the run ended
            db.set_meta("outcome", f"killed: the daemon died without stopping ({reason}); "
                                   f"{counts['samples']} samples recorded")
        db.set_meta("ring_overflows", overflows)
        db.set_meta("logger_stats", stats)
        log("logger_done", overflows=overflows, **stats)
        return {"ring_overflows": overflows, **stats}
    finally:
        if can_log is not None:
            try:
                can_log.stop()
            except Exception as ex:
                log("raw_can_log_close_failed", error=repr(ex))
        db.close()
        for r in (samples, frames, events):
            if r is not None:
                r.close()


# ------------------------------------------------------------------------------ the process


def _dropped(values) -> bool:
    return False


class LoggerProcess:
    """Owns the rings (creator: unlinks them at ``stop``) and the logger child process.

    RT side, per tick (no syscalls, no allocation beyond the call)::

        lp.push_sample(values)          # = lp.samples.push, one float per SAMPLE_COLUMNS entry
        lp.push_frame(msg, is_rx=True)  # raw CAN log (only when raw_log_path was given)
        lp.event(t_s, "warning", "overrun", {"n": 3})

    Create and ``start()`` it before ``rtsetup.apply()`` (big buffers allocated, child not
    forked from a locked, pinned process); the child resets itself to SCHED_OTHER and to the
    CPUs the RT process is not pinned to."""

    def __init__(
        self,
        db_path: str | os.PathLike[str],
        meta: Mapping[str, object] | None = None,
        raw_log_path: str | os.PathLike[str] | None = None,
        *,
        columns: Sequence[str] = SAMPLE_COLUMNS,
        sample_capacity: int = 1 << 16,
        frame_capacity: int = 1 << 16,
        event_capacity: int = 1024,
        event_slot_bytes: int = 1024,
        commit_interval_s: float = 0.2,
        cpus: Sequence[int] | None = None,
        nice: int = 5,
        python: str = sys.executable,
    ):
        self.db_path = os.path.abspath(db_path)
        self.meta = dict(meta or {})
        self.raw_log_path = os.path.abspath(raw_log_path) if raw_log_path else None
        self.columns = tuple(columns)
        self.commit_interval_s = commit_interval_s
        self.cpus = list(cpus) if cpus is not None else None
        self.nice = nice
        self.python = python
        self.samples = SampleRing.create(len(self.columns), sample_capacity)
        self.frames = FrameRing.create(frame_capacity) if self.raw_log_path else None
        self.events = EventRing.create(event_capacity, event_slot_bytes)
        self.push_sample = self.samples.push
        self.summary: dict | None = None
        self._proc: subprocess.Popen | None = None
        self._closed = False

    # RT-side producers ------------------------------------------------------------------
    def push_frame(self, msg, is_rx: bool | None = None) -> bool:
        """Raw CAN log entry; give TX frames a ``timestamp`` (time.time(), like SocketCAN's RX stamps)."""
        if self.frames is None or self._closed:
            return False
        return self.frames.push_message(msg, is_rx)

    def event(self, t_s: float, level: str, event: str, detail: dict | None = None) -> bool:
        """Queue an event row (t_s, level, event, detail) for the events table; never blocks."""
        if self._closed:
            return False
        return self.events.push(t_s, level, event, detail)

    # lifecycle ---------------------------------------------------------------------------
    def _child_cpus(self) -> list[int] | None:
        if self.cpus is not None:
            return self.cpus
        if not hasattr(os, "sched_getaffinity"):
            return None
        mine = os.sched_getaffinity(0)
        every = set(range(os.cpu_count() or 1))
        if mine == every:
            return None
        return sorted(every - mine) or sorted(every)

    def start(self) -> None:
        if self._proc is not None:
            raise RuntimeError("logger already started")
        cfg = {
            "sample_ring": self.samples.name,
            "frame_ring": self.frames.name if self.frames is not None else None,
            "event_ring": self.events.name,
            "db_path": self.db_path,
            "meta": self.meta,
            "raw_log_path": self.raw_log_path,
            "columns": list(self.columns),
            "commit_interval_s": self.commit_interval_s,
            "cpus": self._child_cpus(),
            "nice": self.nice,
        }
        from vvdyno_rt.runtime.procs import child_env

        env = child_env()  # only the RT process talks to systemd
        for k in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):  # no idle BLAS pools
            env.setdefault(k, "1")
        self._proc = subprocess.Popen(
            [self.python, "-m", "vvdyno_rt.telemetry.logger", "--config-stdin"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            env=env,
            close_fds=True,
        )
        self._proc.stdin.write(json.dumps(cfg, default=str).encode() + b"\n")
        self._proc.stdin.flush()

    def wait_ready(self, timeout: float) -> str | None:
        """Block until the child has created the run database and written its meta. None when it has; else
        why not (its error, its death, or the timeout). The daemon calls this before it opens the bus."""
        proc = self._proc
        if proc is None or proc.stdout is None:
            return "logger not started"
        end = time.monotonic() + timeout
        while True:
            left = end - time.monotonic()
            if left <= 0:
                return f"the logger did not create the run database within {timeout:g} s"
            r, _, _ = select.select([proc.stdout], [], [], min(left, 0.5))
            if not r:
                if proc.poll() is not None:
                    return f"the logger exited with status {proc.returncode} before creating the run database"
                continue
            line = proc.stdout.readline()
            if not line:
                proc.wait()
                return f"the logger exited with status {proc.returncode} before creating the run database"
            try:
                msg = json.loads(line)
            except ValueError:
                continue
            if msg.get("ready"):
                return None
            if "error" in msg:
                return str(msg["error"])

    def is_alive(self) -> bool:
        return self._proc is not None and self._proc.poll() is None

    @property
    def pid(self) -> int | None:
        return self._proc.pid if self._proc is not None else None

    def stop(self, timeout: float = 10.0) -> dict | None:
        """Ask the logger to drain everything and finish; wait up to ``timeout``; unlink the rings.
        Returns the logger's summary (counts, ring_overflows) or None if it failed / was killed."""
        if self._closed:
            return self.summary
        proc = self._proc
        for r in (self.samples, self.frames, self.events):
            if r is not None:
                r.mark_closed()
        if proc is not None:
            try:
                out, _ = proc.communicate(b"stop\n", timeout=timeout)
            except subprocess.TimeoutExpired:
                proc.kill()
                out, _ = proc.communicate()
            except (BrokenPipeError, ValueError):
                out = proc.stdout.read() if proc.stdout else b""
                proc.wait()
            for line in reversed((out or b"").decode(errors="replace").splitlines()):
                try:
                    self.summary = json.loads(line)
                    break
                except ValueError:
                    continue
        self._closed = True
        self.push_sample = _dropped  # late pushes after stop are harmless no-ops
        for r in (self.samples, self.frames, self.events):
            if r is not None:
                r.close()
        return self.summary

    @property
    def returncode(self) -> int | None:
        return self._proc.returncode if self._proc is not None else None

    def __enter__(self) -> LoggerProcess:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


# --------------------------------------------------------------------------- child entry point


def _reset_scheduling(cpus, nice: int) -> None:
    try:
        if os.sched_getscheduler(0) not in (os.SCHED_OTHER, getattr(os, "SCHED_BATCH", -1)):
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (OSError, AttributeError):
        pass
    if cpus:
        try:
            os.sched_setaffinity(0, cpus)
        except (OSError, ValueError, AttributeError):
            pass
    if nice:
        try:
            os.nice(nice)
        except OSError:
            pass


def _say(result, obj: dict) -> None:
    """One JSON line to the parent; a parent already gone (the daemon died: its pipe is closed) is not an error
    -- the run database is written all the same."""
    try:
        result.write(json.dumps(obj, default=str) + "\n")
        result.flush()
    except (BrokenPipeError, OSError):
        pass


def _read_line(fd: int) -> tuple[bytes, bytes]:
    """One line from ``fd`` without buffering past what os.read returned: (line, rest)."""
    buf = b""
    while b"\n" not in buf:
        chunk = os.read(fd, 65536)
        if not chunk:
            break
        buf += chunk
    line, _, rest = buf.partition(b"\n")
    return line, rest


def _main(argv: list[str] | None = None) -> int:
    import argparse

    ap = argparse.ArgumentParser(description="vvdyno-rt logger process: rings -> run database")
    ap.add_argument("--config-stdin", action="store_true", help="read one JSON config line from stdin")
    ap.add_argument("--samples")
    ap.add_argument("--frames")
    ap.add_argument("--events")
    ap.add_argument("--db")
    ap.add_argument("--raw-log")
    a = ap.parse_args(argv)

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_IGN)
    # our stdout is the result channel; anything printed (structlog defaults to stdout) -> stderr
    result = os.fdopen(os.dup(1), "w")
    os.dup2(2, 1)
    sys.stdout = sys.stderr

    import structlog

    slog = structlog.wrap_logger(structlog.PrintLogger(sys.stderr), processors=[
        structlog.processors.add_log_level, structlog.processors.TimeStamper(fmt="iso", utc=True),
        # the daemon's format (vvdyno_rt/logs.py): one JSON object a line, so the journal of the unit is one format
        structlog.processors.format_exc_info,
        structlog.processors.JSONRenderer(sort_keys=True, default=str),
    ]).bind(proc="logger", pid=os.getpid())  # fmt: skip

    if a.config_stdin:
        line, rest = _read_line(0)
        if not line.strip():
            slog.error("no_config")
            return 2
        cfg = json.loads(line)
    else:
        rest = b""
        cfg = {"sample_ring": a.samples, "frame_ring": a.frames, "event_ring": a.events,
               "db_path": a.db, "raw_log_path": a.raw_log, "meta": {}}  # fmt: skip
    _reset_scheduling(cfg.get("cpus"), int(cfg.get("nice") or 0))
    slog.info("logger_start", db=cfg["db_path"], raw_log=cfg.get("raw_log_path"))
    try:
        summary = run_logger(
            cfg["sample_ring"],
            cfg.get("frame_ring"),
            cfg["db_path"],
            cfg.get("meta") or {},
            cfg.get("raw_log_path"),
            (lambda: True) if b"stop" in rest else 0,  # stdin: "stop" line or EOF
            event_ring_name=cfg.get("event_ring"),
            commit_interval_s=float(cfg.get("commit_interval_s", 0.2)),
            columns=cfg.get("columns") or SAMPLE_COLUMNS,
            log=lambda ev, **kw: slog.info(ev, **kw),
            on_ready=lambda: _say(result, {"ready": True}),
        )
    except Exception as ex:
        slog.exception("logger_failed", error=repr(ex))
        _say(result, {"error": repr(ex)})
        return 1
    _say(result, summary)
    return 0


if __name__ == "__main__":
    sys.exit(_main())
