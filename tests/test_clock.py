"""Deadline clock and PeriodicSchedule: schedule math (fake clock) and real sleeps."""

from __future__ import annotations

import signal
import time

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vvdyno_rt.runtime import clock
from vvdyno_rt.runtime.clock import HAVE_CLOCK_NANOSLEEP, PeriodicSchedule, monotonic_ns, sleep_until_ns

P = 1_000_000  # 1 ms


class FakeTime:
    """A clock that only moves when the loop 'works' or sleeps (sleep wakes exactly on the deadline)."""

    def __init__(self, t0: int = 10 * P):
        self.now = t0
        self.sleeps: list[int] = []

    def __call__(self) -> int:
        return self.now

    def sleep_until(self, deadline: int) -> None:
        self.sleeps.append(deadline)
        if deadline > self.now:
            self.now = deadline


class TickingFakeTime(FakeTime):
    """Every clock read advances 10 µs (so a busy-wait terminates)."""

    def __call__(self) -> int:
        self.now += 10_000
        return self.now


def fake_schedule(period=P, spin=0, cls=FakeTime):
    ft = cls()
    s = PeriodicSchedule(period, spin, clock=ft)
    s._sleeper = ft
    s.start()
    return s, ft


def test_on_time_ticks_stay_on_the_grid():
    s, ft = fake_schedule()
    t0 = s.deadline_ns
    wakes = []
    for _ in range(5):
        ft.now += P // 3  # work well inside the period
        assert s.wait() == 0
        wakes.append(ft.now)
    assert wakes == [t0 + i * P for i in range(5)]
    assert s.overruns == 0 and s.consecutive_overruns == 0 and s.ticks == 5


def test_overrun_skips_to_next_future_deadline_without_catch_up():
    s, ft = fake_schedule()
    s.wait()
    w0 = ft.now
    ft.now += int(3.5 * P)  # the tick's work ran 3.5 periods
    s.wait()
    assert ft.now == w0 + 4 * P  # next grid point after now, not w0 + P, w0 + 2P, ... in a burst
    assert s.overruns == 1 and s.last_skipped == 3 and s.missed_deadlines == 3
    assert s.consecutive_overruns == 1
    ft.now += P // 10
    s.wait()
    assert ft.now == w0 + 5 * P  # back to the normal rate: one tick per period
    assert s.consecutive_overruns == 0 and s.last_skipped == 0


def test_overrun_exactly_on_the_deadline_counts():
    s, ft = fake_schedule()
    s.wait()
    w0 = ft.now
    ft.now += P  # finished exactly at the next deadline: too late to sleep to it
    s.wait()
    assert s.overruns == 1 and ft.now == w0 + 2 * P


def test_consecutive_overruns_count_and_reset():
    s, ft = fake_schedule()
    s.wait()
    seen = []
    for _ in range(4):
        ft.now += int(1.2 * P)
        s.wait()
        seen.append(s.consecutive_overruns)
    assert seen == [1, 2, 3, 4]
    ft.now += P // 2
    s.wait()
    assert s.consecutive_overruns == 0
    assert s.max_consecutive_overruns == 4 and s.overruns == 4
    assert s.stats()["max_consecutive_overruns"] == 4


@settings(max_examples=200, deadline=None)
@given(st.lists(st.integers(min_value=0, max_value=5 * P), min_size=1, max_size=60))
def test_property_grid_no_burst(works):
    s, ft = fake_schedule()
    anchor = s.deadline_ns
    wakes, overruns = [], 0
    for w in works:
        entered = ft.now + w
        deadline = s.deadline_ns
        ft.now = entered
        s.wait()
        overruns += entered >= deadline
        wakes.append(ft.now)
    assert all((x - anchor) % P == 0 for x in wakes)  # always on the grid
    assert all(b - a >= P for a, b in zip(wakes, wakes[1:]))  # never two ticks within a period
    assert s.overruns == overruns and s.ticks == len(works)


def test_spin_waits_the_rest_busy():
    s, ft = fake_schedule(spin=200_000, cls=TickingFakeTime)
    late = s.wait()
    assert ft.sleeps[-1] == s.current_deadline_ns - 200_000  # slept to deadline - spin, then spun
    assert 0 <= late <= 10_000


def test_spin_must_be_less_than_half_period():
    with pytest.raises(ValueError):
        PeriodicSchedule(P, spin_ns=P // 2)
    with pytest.raises(ValueError):
        PeriodicSchedule(0)


def test_sleep_until_past_deadline_returns_at_once():
    t0 = monotonic_ns()
    sleep_until_ns(t0 - 10 * P)
    assert monotonic_ns() - t0 < 5 * P


@pytest.mark.parametrize("use_cns", [True, False])
@pytest.mark.parametrize("spin", [0, 100_000])
def test_real_lateness_non_negative(use_cns, spin):
    if use_cns and not HAVE_CLOCK_NANOSLEEP:
        pytest.skip("libc has no clock_nanosleep")
    s = PeriodicSchedule(P, spin, use_clock_nanosleep=use_cns)
    assert s.uses_clock_nanosleep == use_cns
    first = s.start()
    lates = [s.wait() for _ in range(150)]
    assert min(lates) >= 0
    assert s.ticks == 150
    # every grid point from the first deadline to the last one was either run or counted as skipped
    assert (s.current_deadline_ns - first) // P + 1 == s.ticks + s.missed_deadlines


@pytest.mark.skipif(not HAVE_CLOCK_NANOSLEEP, reason="libc has no clock_nanosleep")
def test_eintr_retries_to_the_same_absolute_deadline():
    hits = []
    old = signal.signal(signal.SIGALRM, lambda *a: hits.append(1))
    try:
        signal.setitimer(signal.ITIMER_REAL, 0.002, 0.002)
        deadline = monotonic_ns() + 30 * P
        sleep_until_ns(deadline)
        woke = monotonic_ns()
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0, 0)
        signal.signal(signal.SIGALRM, old)
    assert woke >= deadline
    assert len(hits) >= 3  # the sleep really was interrupted


def test_module_exports():
    assert clock.monotonic_ns is time.monotonic_ns
    assert clock.CLOCK_MONOTONIC == time.CLOCK_MONOTONIC
