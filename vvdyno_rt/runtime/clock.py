"""Deadline clock for the fixed-rate loop: CLOCK_MONOTONIC, absolute deadlines, no catch-up.

Python 3.11 has no ``time.clock_nanosleep``; we call libc's through ctypes (ctypes releases the GIL
for the call). ``clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, t)`` returns the error number
directly (it does not set errno); on EINTR we sleep again to the *same* absolute deadline, so a
signal never shortens or lengthens the period. Where libc lacks it we fall back to
``time.sleep(deadline - now)`` (which CPython itself implements with a monotonic deadline).

All times are integer nanoseconds of CLOCK_MONOTONIC (``time.monotonic_ns`` is CLOCK_MONOTONIC on
Linux), so the schedule never accumulates float rounding.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import time

__all__ = [
    "CLOCK_MONOTONIC",
    "HAVE_CLOCK_NANOSLEEP",
    "PeriodicSchedule",
    "monotonic_ns",
    "sleep_until_ns",
]

CLOCK_MONOTONIC: int = getattr(time, "CLOCK_MONOTONIC", 1)
TIMER_ABSTIME = 1
_NS = 1_000_000_000

monotonic_ns = time.monotonic_ns


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


def _load_clock_nanosleep():
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
        fn = libc.clock_nanosleep
    except (OSError, AttributeError):
        return None
    fn.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.POINTER(_Timespec), ctypes.POINTER(_Timespec)]
    fn.restype = ctypes.c_int
    return fn


_clock_nanosleep = _load_clock_nanosleep()
HAVE_CLOCK_NANOSLEEP: bool = _clock_nanosleep is not None


class _AbsSleeper:
    """Sleeps to absolute CLOCK_MONOTONIC deadlines with one preallocated timespec (no per-call ctypes
    allocation). Not thread-safe: one per thread (each PeriodicSchedule owns one)."""

    __slots__ = ("_ts", "_ptr", "_fn", "use_clock_nanosleep")

    def __init__(self, use_clock_nanosleep: bool = True):
        self._ts = _Timespec()
        self._ptr = ctypes.pointer(self._ts)
        self._fn = _clock_nanosleep
        self.use_clock_nanosleep = bool(use_clock_nanosleep and _clock_nanosleep is not None)

    def sleep_until(self, deadline_ns: int) -> None:
        if self.use_clock_nanosleep:
            ts = self._ts
            ts.tv_sec = deadline_ns // _NS
            ts.tv_nsec = deadline_ns % _NS
            fn, ptr = self._fn, self._ptr
            rc = fn(CLOCK_MONOTONIC, TIMER_ABSTIME, ptr, None)
            while rc == errno.EINTR:  # same absolute deadline: a signal does not shift the period
                rc = fn(CLOCK_MONOTONIC, TIMER_ABSTIME, ptr, None)
            if rc == 0:
                return
            # EINVAL etc.: should not happen with a valid timespec; fall through to time.sleep
        delay = deadline_ns - time.monotonic_ns()
        if delay > 0:
            time.sleep(delay / _NS)


def sleep_until_ns(deadline_ns: int, *, use_clock_nanosleep: bool = True) -> None:
    """Sleep until CLOCK_MONOTONIC reaches ``deadline_ns`` (returns at once if already past).

    Allocates a timespec per call; the RT loop should use :class:`PeriodicSchedule` instead."""
    _AbsSleeper(use_clock_nanosleep).sleep_until(deadline_ns)


class PeriodicSchedule:
    """Fixed-rate schedule on absolute CLOCK_MONOTONIC deadlines.

    ``start()`` anchors the grid (first deadline = now + period); each ``wait()`` sleeps to the next
    deadline and returns the lateness in ns (wake time − deadline, ≥ 0 with clock_nanosleep).

    Overrun: if ``wait()`` is entered at or after the deadline it was about to sleep to (the tick's
    work ran past it), the overrun is counted and the schedule skips *forward on the grid* to the first
    deadline still in the future and sleeps to it. A wake-up a period or more after its deadline (the
    process was stopped or starved while asleep) skips the grid points it slept through the same way. Missed deadlines are never caught up in a burst;
    ``last_skipped`` says how many grid points were dropped (so the tick's dt is
    ``(1 + last_skipped) * period``). ``consecutive_overruns`` resets on the first on-time tick; the
    supervisor faults when it reaches its configured N.

    ``spin_ns`` > 0: sleep to ``deadline − spin_ns`` and busy-wait the rest (trades CPU for wake-up
    jitter). It must be shorter than half the period: never busy-wait a whole period (RT throttling
    gives SCHED_FIFO tasks 95 % of a CPU).

    Per-tick work is a few integer operations and one ctypes call (no containers are allocated).
    """

    __slots__ = (
        "period_ns",
        "spin_ns",
        "deadline_ns",
        "ticks",
        "overruns",
        "consecutive_overruns",
        "max_consecutive_overruns",
        "missed_deadlines",
        "last_skipped",
        "last_lateness_ns",
        "max_lateness_ns",
        "_sleeper",
        "_clock",
    )

    def __init__(self, period_ns: int, spin_ns: int = 0, *, use_clock_nanosleep: bool = True, clock=None):
        period_ns = int(period_ns)
        spin_ns = int(spin_ns)
        if period_ns <= 0:
            raise ValueError(f"period_ns must be > 0, got {period_ns}")
        if spin_ns < 0 or 2 * spin_ns >= period_ns:
            raise ValueError(f"spin_ns must be in [0, period_ns/2), got {spin_ns} for period {period_ns}")
        self.period_ns = period_ns
        self.spin_ns = spin_ns
        self._sleeper = _AbsSleeper(use_clock_nanosleep)
        self._clock = clock or time.monotonic_ns  # injectable for tests of the schedule math
        self.deadline_ns = 0
        self.ticks = 0
        self.overruns = 0
        self.consecutive_overruns = 0
        self.max_consecutive_overruns = 0
        self.missed_deadlines = 0
        self.last_skipped = 0
        self.last_lateness_ns = 0
        self.max_lateness_ns = 0

    @property
    def uses_clock_nanosleep(self) -> bool:
        return self._sleeper.use_clock_nanosleep

    def start(self, now_ns: int | None = None) -> int:
        """Anchor the grid: the first deadline is ``now + period``. Returns that deadline."""
        if now_ns is None:
            now_ns = self._clock()
        self.deadline_ns = now_ns + self.period_ns
        return self.deadline_ns

    def advance(self, now_ns: int) -> int:
        """Schedule math without sleeping: given the time ``wait()`` was entered, account for an
        overrun and return the deadline to sleep to. (Split out so tests can drive it with a fake clock.)"""
        d = self.deadline_ns
        if now_ns >= d:  # overrun: this tick's deadline already passed before we got to sleep
            period = self.period_ns
            skipped = (now_ns - d) // period + 1  # grid points we will not run
            d += skipped * period
            self.deadline_ns = d
            self.overruns += 1
            self.missed_deadlines += skipped
            self.last_skipped = skipped
            c = self.consecutive_overruns + 1
            self.consecutive_overruns = c
            if c > self.max_consecutive_overruns:
                self.max_consecutive_overruns = c
        else:
            self.last_skipped = 0
            self.consecutive_overruns = 0
        return d

    def wait(self) -> int:
        """Sleep to the next deadline; returns lateness (ns) of the wake-up, then moves the grid on."""
        clock = self._clock
        if self.deadline_ns == 0:
            self.start()
        d = self.advance(clock())
        spin = self.spin_ns
        if spin:
            self._sleeper.sleep_until(d - spin)
            now = clock()
            while now < d:
                now = clock()
        else:
            self._sleeper.sleep_until(d)
            now = clock()
        late = now - d
        self.last_lateness_ns = late
        if late > self.max_lateness_ns:
            self.max_lateness_ns = late
        period = self.period_ns
        if late >= period:
            # woken a period or more late (a stall in the sleep: SIGSTOP, a host hiccup): the grid points slept
            # through are missed deadlines like those of an overrun, and this tick stands for the last of them
            k = late // period
            d += k * period
            self.missed_deadlines += k
            self.last_skipped += k
            if self.last_skipped == k:  # not already counted as an overrun on entry
                self.overruns += 1
                c = self.consecutive_overruns + 1
                self.consecutive_overruns = c
                if c > self.max_consecutive_overruns:
                    self.max_consecutive_overruns = c
        self.ticks += 1
        self.deadline_ns = d + period
        return late

    @property
    def current_deadline_ns(self) -> int:
        """The deadline the last ``wait()`` woke for (the tick's nominal time)."""
        return self.deadline_ns - self.period_ns

    def stats(self) -> dict[str, int]:
        return {
            "ticks": self.ticks,
            "overruns": self.overruns,
            "consecutive_overruns": self.consecutive_overruns,
            "max_consecutive_overruns": self.max_consecutive_overruns,
            "missed_deadlines": self.missed_deadlines,
            "max_lateness_ns": self.max_lateness_ns,
        }
