"""The safety state machine: start-up, enable, every fault latched and driving U safe, reset, stop."""

import math

import pytest

from vvdyno_rt.config import SupervisorConfig
from vvdyno_rt.supervisor import Fault, State, Supervisor

DT = 1e-3
OK = dict(sensor_age_s=0.001, w=100.0, t_meas=20.0)


def running(**cfg) -> tuple[Supervisor, float]:
    sv = Supervisor(SupervisorConfig(**cfg), DT, safe_u=0.0)
    t = 0.0
    for _ in range(20):
        t += DT
        sv.update(t, **OK)
    assert sv.state == State.READY
    t += DT
    sv.update(t, **OK, enable=True)
    assert sv.state == State.RUNNING and sv.started
    return sv, t


def test_waits_for_fresh_sensors_then_ready_then_running_on_enable():
    sv = Supervisor(SupervisorConfig(), DT)
    for i in range(50):
        assert sv.update(i * DT, sensor_age_s=math.inf, w=0.0, t_meas=0.0) == State.WAIT_SENSORS  # no fault: just waiting
    assert sv.command(0.7) == 0.0
    sv2, t = running()
    assert sv2.command(0.42) == 0.42
    sv2.update(t + DT, **OK, enable=False)
    assert sv2.state == State.READY and sv2.command(0.42) == 0.0


def test_autostart():
    sv = Supervisor(SupervisorConfig(autostart=True), DT)
    for i in range(12):
        sv.update(i * DT, **OK)
    assert sv.state == State.RUNNING


@pytest.mark.parametrize(
    "kwargs, fault",
    [
        (dict(sensor_age_s=0.006), Fault.STALE_SENSOR),
        (dict(w=7000 * 2 * math.pi / 60), Fault.OVERSPEED),
        (dict(t_meas=1450.0), Fault.TORQUE_RANGE),
        (dict(t_meas=float("nan")), Fault.NONFINITE),
        (dict(bus_ok=False), Fault.BUS),
        (dict(consecutive_overruns=20), Fault.OVERRUN),
        (dict(stalled_periods=50), Fault.OVERRUN),
        (dict(dyno_fault_bits=4), Fault.DYNO_FAULT),
        (dict(foreign_commands=1), Fault.SECOND_CONTROLLER),
    ],
)
def test_each_fault_latches_and_commands_safe(kwargs, fault):
    sv, t = running()
    args = {**OK, "enable": True, **kwargs}
    t += DT
    assert sv.update(t, **args) == State.FAULT
    assert sv.fault == fault
    assert sv.command(0.9) == 0.0
    # latched: healthy again, still FAULT
    for _ in range(100):
        t += DT
        sv.update(t, **OK, enable=True)
    assert sv.state == State.FAULT and sv.command(0.9) == 0.0
    ev = sv.drain_events()
    assert any(e[2] == "fault" and e[3]["fault"] == fault.name for e in ev)


def test_e2e_errors_fault_above_limit_within_window():
    sv, t = running(e2e_error_limit=10, e2e_window_s=0.1)
    total = 0
    for _ in range(200):  # 1 error every 20 ticks: 5 per window -> tolerated
        t += DT
        total += 1 if int(t / DT) % 20 == 0 else 0
        sv.update(t, **OK, enable=True, e2e_errors_total=total)
    assert sv.state == State.RUNNING
    for _ in range(15):  # a burst: 15 in 15 ms
        t += DT
        total += 1
        sv.update(t, **OK, enable=True, e2e_errors_total=total)
    assert sv.state == State.FAULT and sv.fault == Fault.E2E


def test_saturation_held_too_long():
    sv, t = running(saturation_hold_s=0.5)
    for _ in range(400):
        t += DT
        sv.update(t, **OK, enable=True, saturated=True)
    assert sv.state == State.RUNNING
    for _ in range(200):
        t += DT
        sv.update(t, **OK, enable=True, saturated=True)
    assert sv.state == State.FAULT and sv.fault == Fault.SATURATION


def test_reset_needs_a_rising_edge_and_returns_to_wait_sensors():
    sv, t = running()
    t += DT
    sv.update(t, **{**OK, "sensor_age_s": 1.0})
    assert sv.state == State.FAULT
    t += DT
    sv.update(t, **OK, reset=True)
    assert sv.state == State.WAIT_SENSORS and sv.fault == Fault.NONE
    # holding reset high does nothing more; the next fault needs a new edge
    for _ in range(20):
        t += DT
        sv.update(t, **OK, reset=True)
    assert sv.state == State.READY
    sv.update(t + DT, **OK, reset=True, enable=True)
    assert sv.state == State.RUNNING
    sv.update(t + 2 * DT, **{**OK, "sensor_age_s": 1.0}, reset=True)
    assert sv.state == State.FAULT
    sv.update(t + 3 * DT, **OK, reset=True)
    assert sv.state == State.FAULT  # no edge


def test_safe_ramp():
    sv, t = running(safe_ramp_per_s=10.0)  # 0.01 per tick
    sv.command(-0.5)
    sv.trip(t, Fault.BUS)
    us = [sv.command(-0.5) for _ in range(60)]
    assert us[0] == pytest.approx(-0.49)
    assert us[-1] == 0.0 and all(b >= a for a, b in zip(us, us[1:]))


def test_stopping_is_final():
    sv, t = running()
    sv.stop(t)
    assert sv.state == State.STOPPING and sv.command(0.5) == 0.0
    sv.update(t + DT, **OK, enable=True, reset=True)
    assert sv.state == State.STOPPING


def test_a_long_stall_faults_only_while_running():
    """One stall of max_stall_periods: the drive has been without commands (its own 10 ms timeout put it at
    U = 0) -- a fault while RUNNING; shorter stalls and stalls before RUNNING are not."""
    sv, t = running()
    t += DT
    # shorter than a stall: not a fault, but the first command after the gap is the safe one (READY for a tick)
    assert sv.update(t, **OK, enable=True, stalled_periods=49) == State.READY
    assert sv.command(0.7) == 0.0
    t += DT
    assert sv.update(t, **OK, enable=True) == State.RUNNING and sv.started  # bumpless restart
    assert sv.update(t + DT, **OK, enable=True, stalled_periods=2) == State.RUNNING  # < gap_safe_periods
    t += 0.05
    assert sv.update(t, **OK, enable=True, stalled_periods=50) == State.FAULT
    ev = [e for e in sv.drain_events() if e[2] == "fault"]
    assert ev[-1][3] == {"fault": "OVERRUN", "code": 8, "stalled_ms": 50.0}
    sv2 = Supervisor(SupervisorConfig(), DT)
    assert sv2.update(0.0, **OK, stalled_periods=500) != State.FAULT
