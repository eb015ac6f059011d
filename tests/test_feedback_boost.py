"""The speed loop's band boost (controller.feedback.boost_*, docs/controller.md#noise-aware-layer): the speed error through 1 + k BP(s) before C.
What runs per tick (Feedback.step) is the transfer the design's margins are computed on, it is off unless set, and a
bad value is refused naming its field."""

from __future__ import annotations

import cmath
import math

import numpy as np
import pytest
from scipy import signal

from vvdyno_rt.config import ConfigError, load_config
from vvdyno_rt.control.core import Controller
from vvdyno_rt.control.design import boost_tf, discrete_loop, margins
from vvdyno_rt.control.feedback import Feedback
from vvdyno_rt.errors import DesignError
from vvdyno_rt.flags import SATURATED

LAYER = ["config/paper-rig.yaml", "config/noise-aware.yaml"]
OFF = ["controller.feedback.boost_hz=null"]
BOOST = ["controller.feedback.boost_hz=2.5", "controller.feedback.boost_q=1.2", "controller.feedback.boost_gain=0.8"]


def test_off_unless_set():
    for layers in ([], ["config/paper-rig.yaml"], LAYER + ["config/paper-literal.yaml"]):
        cfg = load_config(layers, ["controller.feedback.boost_hz=null"] if len(layers) > 1 else [])
        assert cfg.controller.feedback.boost_hz is None
        des = Controller.from_config(cfg).design
        assert des.summary()["boost"] is None
        t = boost_tf(des, des.dt)
        assert t.num == [1.0] and t.den == [1.0]
    assert load_config(["config/paper-rig.yaml"]).controller.feedback.boost_hz is None  # the default rig: off
    assert load_config(LAYER).controller.feedback.boost_hz == 1.2  # the noise-aware layer uses it


def test_off_while_clamped_or_recovering():
    """A saturated step's error belongs to the saturation recovery: the boost would amplify the handback (verify
    response 1 mph/s: 129 ms instead of 87). While U is clamped its state is cleared, and it starts again from rest."""
    c = Controller.from_config(load_config(LAYER))
    c.reset(100.0, 0.0, 2100 * 6894.757)
    for _ in range(200):
        c.step(100.0, 0.0, 2100 * 6894.757)
    for _ in range(300):  # a torque far beyond what the dyno can hold: U clamps
        st = c.step(100.0, 400.0, 2100 * 6894.757)
    assert st.flags & SATURATED
    assert (c.fb.bx1, c.fb.bx2, c.fb.by1, c.fb.by2) == (0.0, 0.0, 0.0, 0.0)
    # and off means exactly C(e): the same step as the unboosted design's from the same state
    des0 = Controller.from_config(load_config(LAYER, OFF)).design
    f1, f0 = Feedback(c.design), Feedback(des0)
    f1.reset(0.0)
    f0.reset(0.0)
    for x in (0.01, -0.02, 0.005):
        assert f1.step(x, 0.0, False) == f0.step(x, 0.0)


@pytest.mark.parametrize("bad, field", [
    ("controller.feedback.boost_hz=0", "boost_hz"),
    ("controller.feedback.boost_hz=500", "boost_hz"),
    ("controller.feedback.boost_q=0.01", "boost_q"),
    ("controller.feedback.boost_gain=-1", "boost_gain"),
    ("controller.feedback.boost_gain=abc", "boost_gain"),
])
def test_bad_values_name_their_field(bad, field):
    with pytest.raises(ConfigError, match=field):
        load_config(LAYER, ["controller.feedback.boost_hz=2", bad] if field != "boost_hz" else [bad])


def test_above_nyquist_is_a_design_error():
    cfg = load_config(LAYER, ["loop.rate_hz=100", "controller.feedback.omega_n_rad_s=20",
                              "controller.feedback.slow_pole_rad_s=5", "controller.sensors.speed_filter_rad_s=null",
                              "controller.feedback.boost_hz=60"])
    with pytest.raises(DesignError, match="boost_hz"):
        Controller.from_config(cfg)


def test_gain_one_plus_k_at_the_centre_one_at_dc_and_nyquist():
    des = Controller.from_config(load_config(LAYER, BOOST)).design
    t = boost_tf(des, des.dt)
    w0 = 2 * math.pi * 2.5
    assert abs(t(cmath.exp(1j * w0 * des.dt)) - 1.8) < 1e-9  # Tustin pre-warped at the centre: exact there
    assert abs(t(1.0) - 1.0) < 1e-12 and abs(t(-1.0) - 1.0) < 1e-9
    tc = boost_tf(des, None)
    assert abs(tc(1j * w0) - 1.8) < 1e-12
    assert abs(t.num[1] - t.den[1]) < 1e-12  # the band-pass part has no z^-1 term (Feedback relies on it)


def test_the_tick_runs_the_designed_transfer():
    """Feedback.step on a random speed error = lfilter of C(z) B(z), the product the margins are computed on."""
    des = Controller.from_config(load_config(LAYER, BOOST)).design
    fb = Feedback(des, anti_windup=False)
    fb.reset(0.0)
    rng = np.random.default_rng(3)
    e = rng.normal(0.0, 0.01, 3000)
    got = np.array([fb.step(float(x), 0.0) for x in e])
    cb = des.c_discrete * boost_tf(des, des.dt)
    want = signal.lfilter(cb.num, cb.den, e)
    assert np.max(np.abs(got - want)) < 1e-9 * np.max(np.abs(want))
    # and without the boost the same error gives something else (the test can tell)
    fb0 = Feedback(Controller.from_config(load_config(LAYER, OFF)).design, anti_windup=False)
    fb0.reset(0.0)
    plain = np.array([fb0.step(float(x), 0.0) for x in e])
    assert np.max(np.abs(plain - want)) > 1e-3 * np.max(np.abs(want))


def test_margins_include_it():
    c0 = Controller.from_config(load_config(LAYER, OFF))
    c1 = Controller.from_config(load_config(LAYER, BOOST))
    pm0 = c0.design.checks["discrete"]["phase_margin_deg"]
    pm1 = c1.design.checks["discrete"]["phase_margin_deg"]
    assert pm1 < pm0 - 1.0  # the boost's phase tail reaches the crossover
    explicit = margins(discrete_loop(c0.design, 1) * boost_tf(c1.design, c1.design.dt), c1.design.dt)
    assert abs(explicit[1] - pm1) < 1e-4  # (the same product, multiplied in another order)
    # loop gain at the centre: (1 + k) times the unboosted one's
    z = cmath.exp(2j * math.pi * 2.5 * c0.dt)
    l0, l1 = discrete_loop(c0.design, 1)(z), discrete_loop(c1.design, 1)(z)
    assert abs(l1 / l0 - 1.8) < 1e-3  # (high-order polynomials near z = 1: ~1e-5 of rounding)


def test_reset_clears_the_boost_state():
    des = Controller.from_config(load_config(LAYER, BOOST)).design
    fb = Feedback(des)
    fb.reset(0.0)
    first = [fb.step(0.01, 0.0) for _ in range(50)]
    fb.reset(0.0)
    again = [fb.step(0.01, 0.0) for _ in range(50)]
    assert first == again
