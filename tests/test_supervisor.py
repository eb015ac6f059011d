"""The safety state machine: start-up, enable, every fault latched and driving U safe, reset, stop."""

import math

import pytest

from vvdyno_rt.config import SupervisorConfig
from vvdyno_rt.runtime.supervisor import Fault, State, Supervisor

DT = 1e-3
OK = dict(sensor_age_s=0.001, w=100.0, t_meas=20.0)
SLOW = dict(sensor_age_s=0.001, w=1.0, t_meas=2.0)  # 9.5 rpm: below reset_max_speed_rpm (50)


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


def test_saturation_in_short_bursts_most_of_the_time_is_a_limit_cycle_fault():
    """A bang-bang limit cycle (measured through a 12 Hz shaft: saturated 85-89 % of the ticks, no run over 64 ms)
    never trips the continuous-hold rule; the duty rule (saturated share over ~saturation_hold_s) does."""
    sv, t = running(saturation_hold_s=0.5)
    pattern = [True] * 60 + [False] * 8  # 88 %, 60 ms bursts
    n = 0
    while sv.state == State.RUNNING and n < 5000:
        t += DT
        sv.update(t, **OK, enable=True, saturated=pattern[n % len(pattern)])
        n += 1
    assert sv.fault == Fault.SATURATION and sv.fault_detail["reason"] == "duty"
    assert sv.fault_detail["duty"] >= 0.75 and sv.fault_detail["window_s"] == 0.5
    assert 0.5 < n * DT < 1.5  # ~ -0.5 s ln(1 - 0.75 / 0.88) = 0.95 s
    # a busy but healthy loop (20 % of the ticks, in 100 ms bursts) runs on
    sv, t = running(saturation_hold_s=0.5)
    for k in range(10_000):
        t += DT
        sv.update(t, **OK, enable=True, saturated=(k % 500) < 100)
    assert sv.state == State.RUNNING
    # continuous saturation is still the hold rule's (held_s), before the duty average gets there
    sv, t = running(saturation_hold_s=0.5)
    while sv.state == State.RUNNING:
        t += DT
        sv.update(t, **OK, enable=True, saturated=True)
    assert sv.fault == Fault.SATURATION and "held_s" in sv.fault_detail


def test_reset_needs_a_rising_edge_and_returns_to_wait_sensors():
    sv, t = running()
    t += DT
    sv.update(t, **{**OK, "sensor_age_s": 1.0})
    assert sv.state == State.FAULT
    t += DT
    sv.update(t, **SLOW, reset=True)  # the cause (a stale cell) has cleared and the shaft is slow
    assert sv.state == State.WAIT_SENSORS and sv.fault == Fault.NONE
    # holding reset high does nothing more; the next fault needs a new edge
    for _ in range(20):
        t += DT
        sv.update(t, **SLOW, reset=True)
    assert sv.state == State.READY
    sv.update(t + DT, **SLOW, reset=True, enable=True)
    assert sv.state == State.RUNNING
    sv.update(t + 2 * DT, **{**SLOW, "sensor_age_s": 1.0}, reset=True)
    assert sv.state == State.FAULT
    sv.update(t + 3 * DT, **SLOW, reset=True)
    assert sv.state == State.FAULT  # no edge


# ----------------------------------------------------------------------------- enable expiry


def test_enable_not_refreshed_expires_running_to_ready_with_the_safe_command():
    """Reproduction: one enable request used to hold RUNNING forever. Now it is fresh for enable_timeout_ms
    after the request that carried it (enable_seq counts accepted requests): RUNNING -> READY, safe U."""
    sv = Supervisor(SupervisorConfig(enable_timeout_ms=100.0), DT, safe_u=0.0)
    t = 0.0
    for _ in range(20):
        t += DT
        sv.update(t, **OK, enable_seq=0)
    t += DT
    assert sv.update(t, **OK, enable=True, enable_seq=1) == State.RUNNING  # one request
    assert sv.command(0.6) == 0.6
    t_req = t
    while t < t_req + 0.099:  # the same request, not refreshed: still within the timeout
        t += DT
        assert sv.update(t, **OK, enable=True, enable_seq=1) == State.RUNNING
    for _ in range(3):
        t += DT
        sv.update(t, **OK, enable=True, enable_seq=1)
    assert sv.state == State.READY and sv.command(0.6) == 0.0
    ev = [e for e in sv.drain_events() if e[2] in ("enable_expired", "state")]
    assert ev[-2][2] == "enable_expired" and ev[-1][3]["reason"] == "enable_expired"
    # a stale enable does not start it again; a fresh request (refresh) does
    t += DT
    assert sv.update(t, **OK, enable=True, enable_seq=1) == State.READY
    t += DT
    assert sv.update(t, **OK, enable=True, enable_seq=2) == State.RUNNING


def test_refreshed_enable_keeps_running_and_autostart_is_unaffected():
    sv = Supervisor(SupervisorConfig(enable_timeout_ms=100.0), DT)
    t, seq = 0.0, 0
    for i in range(1000):
        t += DT
        if i % 50 == 0:
            seq += 1  # a refresh every 50 ms
        sv.update(t, **OK, enable=True, enable_seq=seq)
    assert sv.state == State.RUNNING
    sv2 = Supervisor(SupervisorConfig(autostart=True, enable_timeout_ms=10.0), DT)
    for i in range(1000):
        sv2.update(i * DT, **OK, enable_seq=0)
    assert sv2.state == State.RUNNING


# ----------------------------------------------------------------------------- reset rule


def _fault(fault_inputs: dict, **cfg) -> tuple[Supervisor, float]:
    sv, t = running(**cfg)
    t += DT
    sv.update(t, **{**OK, **fault_inputs})
    assert sv.state == State.FAULT
    sv.drain_events()
    return sv, t


def _refused(sv: Supervisor) -> list[str]:
    return [e[3]["reason"] for e in sv.drain_events() if e[2] == "reset_refused"]


def test_reset_refused_while_the_shaft_is_fast_then_accepted_when_slow():
    """Reproduction: a reset cleared a latched fault whatever the shaft did. Now |w| < reset_max_speed_rpm."""
    sv, t = _fault({"sensor_age_s": 1.0})
    t += DT
    sv.update(t, **OK, reset=True)  # 100 rad/s = 955 rpm
    assert sv.state == State.FAULT and sv.fault == Fault.STALE_SENSOR
    assert "rpm" in _refused(sv)[0]
    t += DT
    sv.update(t, **OK)
    t += DT
    sv.update(t, **SLOW, reset=True)
    assert sv.state == State.WAIT_SENSORS


@pytest.mark.parametrize("fault_inputs, persisting, cleared", [
    ({"sensor_age_s": 1.0}, {"sensor_age_s": 1.0}, {}),
    ({"w": 1000.0}, {"w": 1000.0}, {}),  # overspeed: still fast (and beyond the reset speed)
    ({"t_meas": 5000.0}, {"t_meas": 5000.0}, {}),
    ({"bus_ok": False}, {"bus_ok": False}, {}),
    ({"dyno_fault_bits": 4}, {"dyno_fault_bits": 4}, {}),
    ({"foreign_commands": 1}, {"foreign_commands": 2}, {"foreign_commands": 2}),
])
def test_reset_refused_while_the_cause_persists(fault_inputs, persisting, cleared):
    sv, t = _fault(fault_inputs)
    fault = sv.fault
    t += DT
    sv.update(t, **{**SLOW, **persisting}, reset=True)
    assert sv.state == State.FAULT and sv.fault == fault
    assert _refused(sv), fault
    # the cause gone (a second controller: quiet for reset_quiet_ms): the next reset edge is accepted
    for _ in range(150):
        t += DT
        sv.update(t, **{**SLOW, **cleared})
    t += DT
    sv.update(t, **{**SLOW, **cleared}, reset=True)
    assert sv.state == State.WAIT_SENSORS, (fault, _refused(sv))


def test_reset_refused_while_e2e_errors_persist():
    sv, t = _fault({"e2e_errors_total": 50})
    errors = 50
    for _ in range(5):
        t += DT
        errors += 5  # the bad frames keep coming
        sv.update(t, **SLOW, e2e_errors_total=errors, reset=True)
        sv.update(t, **SLOW, e2e_errors_total=errors)
    assert sv.state == State.FAULT and any("E2E" in r for r in _refused(sv))
    for _ in range(1000):  # the bucket drains (10 errors per 0.1 s)
        t += DT
        sv.update(t, **SLOW, e2e_errors_total=errors)
    sv.update(t + DT, **SLOW, e2e_errors_total=errors, reset=True)
    assert sv.state == State.WAIT_SENSORS


def test_refused_control_requests_are_events_rate_limited_and_change_nothing():
    sv, t = running()
    sv.drain_events()
    for i in range(1, 3001):  # 3 s of refused requests, one a tick
        t += DT
        sv.update(t, **OK, enable=True, control_refused=(i, "MAC wrong (forged or wrong key)"))
    assert sv.state == State.RUNNING
    ev = [e for e in sv.drain_events() if e[2] == "control_refused"]
    assert 3 <= len(ev) <= 4 and ev[0][3]["reason"].startswith("MAC wrong")  # the first, then one a second
    assert sum(e[3]["refused"] for e in ev) == ev[-1][3]["total"]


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


def test_a_stall_inside_the_tick_is_the_stall_fault_too():
    """Seen in CI on 2026-12-23: a 0.3 s SIGSTOP after the tick's clock read made its command late (READY for the
    tick) and the next tick, which saw the 300-period gap, found READY, not RUNNING -- the stall rule did not apply
    and the run resumed. A tick as late as a stall is the OVERRUN fault; a shorter one READY for one tick."""
    sv, t = running()
    sv.late(t, 20.0)
    assert sv.state == State.READY and sv.command(0.7) == 0.0
    t += DT
    assert sv.update(t, **OK, enable=True) == State.RUNNING
    sv.late(t, 302.5)  # max_stall_periods (50) x 1 ms = 50 ms
    assert sv.state == State.FAULT and sv.fault == Fault.OVERRUN and sv.command(0.7) == 0.0
    ev = [e for e in sv.drain_events() if e[2] == "fault"]
    assert ev[-1][3] == {"fault": "OVERRUN", "code": 8, "stalled_ms": 302.5, "reason": "late"}


def _drive(sv: Supervisor, t: float, torque, seconds: float, **extra) -> tuple[float, float | None]:
    """Feed the cell torque torque(t) for `seconds`; (time, when it faulted or None)."""
    t_fault = None
    for _ in range(int(round(seconds / DT))):
        t += DT
        sv.update(t, sensor_age_s=0.001, w=100.0, t_meas=torque(t), enable=True, **extra)
        if t_fault is None and sv.state == State.FAULT:
            t_fault = t
    return t, t_fault


def test_a_ringing_shaft_is_the_oscillation_fault_and_a_torque_step_is_not():
    """A sustained 12 Hz ring of 6 N m RMS on the cell trips OSCILLATION after the hold (0.5 s) plus the RMS's
    rise; 3 N m RMS does not (limit 4); nor does a 100 N m step in 10 ms (an e-motor's tip-in), nor a series of
    them every 0.3 s, each ringing the high-pass for ~0.1 s."""
    import random

    rnd = random.Random(1)
    noise = lambda: rnd.gauss(0.0, 0.3)  # noqa: E731 - the cell's noise
    sv, t = running()
    t0 = t
    t, tf = _drive(sv, t, lambda x: 20.0 + 6.0 * math.sqrt(2) * math.sin(2 * math.pi * 12 * (x - t0)) + noise(), 3.0)
    assert sv.fault == Fault.OSCILLATION and tf is not None and 0.5 < tf - t0 < 0.9, (tf and tf - t0)
    d = sv.fault_detail
    assert d["rms_nm"] > 4.0 and d["limit_nm"] == 4.0 and d["above_hz"] == 5.0 and d["hold_s"] == 0.5
    assert sv.command(0.6) == 0.0  # the safe command
    # 3 N m RMS rings on
    sv, t = running()
    t0 = t
    t, tf = _drive(sv, t, lambda x: 20.0 + 3.0 * math.sqrt(2) * math.sin(2 * math.pi * 12 * (x - t0)) + noise(), 5.0)
    assert tf is None and sv.state == State.RUNNING
    # steps: 100 N m within 10 ms, up and down every 0.3 s for 6 s
    sv, t = running()
    t0 = t

    def steps(x: float) -> float:
        ph = (x - t0) % 0.6
        up = min(1.0, ph / 0.01) if ph < 0.3 else max(0.0, 1.0 - (ph - 0.3) / 0.01)
        return 20.0 + 100.0 * up + noise()

    t, tf = _drive(sv, t, steps, 6.0)
    assert tf is None and sv.state == State.RUNNING
    assert sv.osc.ms > 0.0  # the statistic did see the steps


def test_oscillation_reset_refused_while_it_rings_and_the_limit_can_only_be_switched_off_knowingly():
    from vvdyno_rt.config import ConfigError, load_config

    sv, t = running()
    t0 = t
    ring = lambda x: 8.0 * math.sin(2 * math.pi * 16 * (x - t0))  # noqa: E731
    t, tf = _drive(sv, t, ring, 2.0)
    assert sv.fault == Fault.OSCILLATION
    assert "still rings" in (sv.cause_cleared(t, fresh=True, w=1.0, t_meas=ring(t)) or "")
    for _ in range(300):  # the ring decays at the safe command: the reset is accepted
        t += DT
        sv.update(t, **SLOW)
    assert sv.cause_cleared(t, fresh=True, w=1.0, t_meas=2.0) is None
    with pytest.raises(ConfigError, match="oscillation_limit_nm"):
        load_config(sets=["supervisor.oscillation_limit_nm=null"])
    with pytest.raises(ConfigError, match="oscillation_limit_nm"):
        load_config(sets=["supervisor.oscillation_limit_nm=500"])
    with pytest.raises(ConfigError, match=r"oscillation_above_hz 50 Hz: expected below 0.4 x loop.rate_hz = 40 Hz"):
        load_config(sets=["loop.rate_hz=100", "supervisor.oscillation_above_hz=50"])  # the guests' 100 Hz loop
    cfg = load_config(sets=["supervisor.oscillation_limit_nm=null", "supervisor.unsafe_acknowledge=[oscillation_limit_nm]"])
    sv = Supervisor(cfg.supervisor, DT)
    assert sv.osc is None


def test_offline_oscillation_metric_is_the_supervisors_statistic():
    """metrics.cell_oscillation (offline, scipy) equals what the supervisor computes tick by tick, and
    cell_oscillation_max_nm crosses the limit exactly where the fault trips."""
    import numpy as np

    from vvdyno_rt.reports import metrics
    from vvdyno_rt.config import Config

    rng = np.random.default_rng(2)
    tt = np.arange(3000) * DT
    x = 20.0 + np.where(tt > 1.0, 7.0 * np.sin(2 * np.pi * 14 * tt), 0.0) * np.clip((tt - 1.0) / 1.5, 0, 1) \
        + rng.normal(0, 0.3, len(tt))
    cfg = Config()
    sv = Supervisor(cfg.supervisor, DT)
    ms = []
    for v in x:
        sv.osc.step(float(v))
        ms.append(sv.osc.ms)
    assert np.allclose(metrics.cell_oscillation(cfg, x, DT), np.sqrt(ms), rtol=1e-9, atol=1e-9)
    lim = cfg.supervisor.oscillation_limit_nm
    rms = np.sqrt(np.array(ms))
    over = rms > lim
    # the first sample where it has been over the limit for more than the hold
    run_ = 0
    k_trip = None
    for k, o in enumerate(over):
        run_ = run_ + 1 if o else 0
        if run_ * DT > cfg.supervisor.oscillation_hold_s:
            k_trip = k
            break
    assert k_trip is not None
    assert metrics.cell_oscillation_max(cfg, x[:k_trip + 1], DT) > lim
    assert metrics.cell_oscillation_max(cfg, x[:k_trip - 5], DT) <= lim
