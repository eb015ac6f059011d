"""Property tests of the control core against arbitrary measurement histories (hypothesis): the command is
always finite and within its limits, and no clamp latches -- whatever happened before, a shaft that then
stays clearly too fast gets U off the upper limit (and a shaft too slow gets it off the lower one)."""

import math

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import pytest

from vvdyno_rt.config import Config, load_config
from vvdyno_rt.control.core import Controller

CFG = Config()
# noise-aware: Kalman observers, the interval speed estimator (its bias learns from whatever the history was), the guard
NOISE_AWARE = load_config(["config/paper-rig.yaml", "config/noise-aware.yaml"])
DP = CFG.rig.dp_nominal_pa
LIM = CFG.controller.limits

segment = st.tuples(
    st.integers(1, 200),  # ticks
    st.floats(-30.0, 30.0),  # shaft speed offset from w_v [rad/s] (jumps included)
    st.floats(-150.0, 150.0),  # measured torque [N m]
)


@pytest.mark.parametrize("cfg", [CFG, NOISE_AWARE], ids=["default", "noise-aware"])
@settings(max_examples=60, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True)
@given(history=st.lists(segment, min_size=1, max_size=12), direction=st.sampled_from([1.0, -1.0]))
def test_command_is_bounded_and_no_clamp_latches(cfg, history, direction):
    ctl = Controller.from_config(cfg)
    ctl.reset(100.0, 0.0, DP)
    for n, dw, t in history:
        for _ in range(n):
            u = ctl.step(ctl.last.w_v + dw, t, DP).u
            assert math.isfinite(u) and LIM.u_min <= u <= LIM.u_max
    # then the shaft stays 2 rad/s too fast (direction +1) or too slow (-1) at a steady torque: within 0.5 s
    # the feedback must have moved U off the limit that would make it worse
    t_hold = 20.0
    for _ in range(500):
        u = ctl.step(ctl.last.w_v + 2.0 * direction, t_hold, DP).u
    assert (u < LIM.u_max) if direction > 0 else (u > LIM.u_min), (u, ctl.flags, ctl.recovery.delta, ctl.last.u_ff, ctl.last.u_fb)
