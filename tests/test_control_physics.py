"""The physics and the design, pinned: observer, eq. 7 -> 8, Youla synthesis, discretization, eq. 19, signs."""

import math

import numpy as np
import pytest
from scipy import signal

from vvdyno_rt.config import Config, load_config
from vvdyno_rt.control.core import Controller
from vvdyno_rt.control.design import Tf
from vvdyno_rt.control.from_config import design as design_of, vehicle as vehicle_params
from vvdyno_rt.control.feedback import Feedback
from vvdyno_rt.control.feedforward import ActuatorInversion, Feedforward, ModelInversion
from vvdyno_rt.control.observer import TorqueObserver, observer_matrices
from vvdyno_rt.control.vehicle import RoadLoad, VirtualVehicle
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LITERAL = [ROOT / "config/paper-rig.yaml", ROOT / "config/paper-literal.yaml"]


def shaft_truth(t_veh, t_dyno, dt, j_dyno=0.2436, j_trans=0.0064, w0=50.0):
    """Integrate eq. 1 finely; return w and T_meas per docs/physics.md#sign-conventions (positive when the vehicle drives the dyno)."""
    j = j_dyno + j_trans
    w = np.empty(len(t_veh))
    x = w0
    for i in range(len(t_veh)):
        w[i] = x
        x += dt * (t_veh[i] + t_dyno[i]) / j
    t_meas = (j_dyno / j) * t_veh - (j_trans / j) * t_dyno
    return w, t_meas


@pytest.mark.parametrize("order", [2, 3])
def test_observer_converges_to_true_vehicle_torque(order):
    dt = 1e-3
    n = 3000
    t = np.arange(n) * dt
    t_veh = 40.0 + 30.0 * np.sin(2 * math.pi * 0.5 * t)  # slowly varying vehicle torque
    t_dyno = -0.9 * t_veh + 5.0 * np.sin(2 * math.pi * 3 * t)  # some dyno torque, not equal and opposite
    w, t_meas = shaft_truth(t_veh, t_dyno, dt)
    obs = TorqueObserver(0.0064, 500.0, dt, order)
    obs.reset(w[0], 0.0)  # start wrong by 40 N*m
    est = np.array([obs.step(tm, ww) for tm, ww in zip(t_meas, w)])
    err = est[200:] - t_veh[200:]
    # double pole at 500 rad/s: lag on a 94 N*m/s ramp is ~2*94/500 = 0.4 N*m; order 3 has no ramp lag
    assert np.max(np.abs(err)) < (0.6 if order == 2 else 0.1)
    assert abs(est[0] - t_veh[0]) > 5  # it really started wrong


def test_observer_zoh_is_exact():
    """The discrete observer equals the continuous one under held inputs (scipy lsim with zoh interp)."""
    dt = 1e-3
    A, B = observer_matrices(0.0064, 500.0, 2)
    sys = signal.StateSpace(A, B, np.eye(2), np.zeros((2, 2)))
    n = 200
    u = np.column_stack([np.linspace(0, 50, n), np.linspace(10, 12, n)])
    tt = np.arange(n) * dt
    _, _, x = signal.lsim(sys, u, tt, X0=[10.0, 0.0], interp=False)
    obs = TorqueObserver(0.0064, 500.0, dt, 2)
    obs.reset(10.0, 0.0)
    for k in range(n - 1):
        obs.step(u[k, 0], u[k, 1])
        assert obs.t_hat == pytest.approx(x[k + 1, 1], abs=1e-9)
        assert obs.w_hat == pytest.approx(x[k + 1, 0], abs=1e-9)


def test_poles_of_the_observer():
    A, _ = observer_matrices(0.0064, 500.0, 2)
    assert np.allclose(np.linalg.eigvals(A), [-500, -500], atol=1e-3)
    A3, _ = observer_matrices(0.0064, 500.0, 3)
    assert np.allclose(np.sort(np.linalg.eigvals(A3).real), [-500] * 3, atol=1.0)


def test_perfect_tracking_gives_the_desired_dyno_torque_eq7_to_eq8():
    """With T̂ = T_veh and w = w_v, the feedforward torque (eq. 15 = eq. 7) equals eq. 5 / eq. 8."""
    cfg = Config()
    dt = 1e-4
    veh = VirtualVehicle(vehicle_params(cfg.vehicle), dt)
    veh.reset(20.0)
    road = RoadLoad.from_config(cfg.vehicle)
    j_veh, j_shaft = cfg.vehicle.j_veh_kgm2, cfg.rig.j_shaft_kgm2
    ff = Feedforward(j_shaft=j_shaft, j_veh=j_veh, k_nm_per_u=116.8, a_rad_s=5.5556, damping=0.0667, lambda_rad_s=300,
                     dt=dt, dp_nominal_pa=1.45e7, damping_compensation=True, pressure_compensation=False)
    ts = np.arange(0, 2.0, dt)
    t_veh = 60.0 * np.sin(1.3 * ts) + 20.0
    w = np.empty(len(ts))
    t_ff = np.empty(len(ts))
    for i, tv in enumerate(t_veh):
        w[i] = veh.w_v
        t_ff[i] = ff.torque(tv, road.torque(veh.w_v))
        veh.step(tv)
    dw = np.gradient(w, dt)
    t_des = -(j_veh - j_shaft) * dw - np.array([road.torque(x) for x in w])  # eq. 5 / eq. 8
    assert np.max(np.abs(t_ff[5:-5] - t_des[5:-5])) < 1e-3 * np.max(np.abs(t_des))
    # and the shaft then indeed follows: J_shaft dw/dt = T_veh + T_dyno (eq. 1)
    assert np.allclose(j_shaft * dw[5:-5], (t_veh + t_ff)[5:-5], atol=1e-3)


@pytest.mark.parametrize("preset", ["default", "literal-derived"])
def test_synthesized_c_meets_t0(preset):
    cfg = Config() if preset == "default" else load_config(LITERAL, ["controller.feedback.gain_override=null"])
    des = design_of(cfg)
    for w in (0.1, 1.0, 3.0, 10.0, 30.0, 100.0):
        s = 1j * w
        cm = des.c(s) * des.model(s)
        assert abs(cm / (1 + cm) - des.target(s)) < 1e-6 * abs(des.target(s))
    assert des.checks["closed_loop_vs_T0_max_rel_err"] < 1e-6


def _realised_response(fb: Feedback, w_rad_s: float, dt: float) -> complex:
    """Drive the runtime Feedback with e = sin(w t) and fit its steady-state output (amplitude, phase)."""
    fb.reset(0.0)
    periods = max(3, int(math.ceil(1.0 * w_rad_s / (2 * math.pi))))
    n_settle = int(5.0 / dt)  # integrator + filter settle
    n = int(periods * 2 * math.pi / w_rad_s / dt)
    ys, es = [], []
    for k in range(n_settle + n):
        e = math.sin(w_rad_s * k * dt)
        y = fb.step(e, 0.0)
        if k >= n_settle:
            ys.append(y)
            es.append(k * dt)
    tt = np.array(es)
    # least squares on [sin, cos, 1] (the integrator leaves a constant offset)
    M = np.column_stack([np.sin(w_rad_s * tt), np.cos(w_rad_s * tt), np.ones_like(tt)])
    a, b, _ = np.linalg.lstsq(M, np.array(ys), rcond=None)[0]
    return complex(a, b)  # y = Re{(a + j b) e^{jwt}/j}... amplitude a in phase, b in quadrature


def test_discrete_feedback_matches_continuous_below_100_rad_s():
    cfg = Config()
    des = design_of(cfg)
    dt = cfg.loop.dt_s
    for w in (0.5, 2.0, 10.0, 40.0, 99.0):
        got = _realised_response(Feedback(des, anti_windup=False), w, dt)
        c = des.c(1j * w)
        want = complex(c.real, c.imag)  # sin input: output = |C| sin(wt + arg C) = Re(C) sin + Im(C) cos
        assert abs(got - want) < 0.01 * abs(want), (w, got, want)


def test_paper_literal_reproduces_eq19():
    des = design_of(load_config(LITERAL))
    assert des.structure == "paper"
    assert des.gain == pytest.approx(158.7)
    # numerator s^2 + 5.89 s + 4.49 (the paper rounds Gp's 5.9 and 4.5), denominator s (s + 20)
    num = np.array(des.c.num) / des.gain
    assert num == pytest.approx([1.0, 5.89, 4.49], rel=3e-3)
    assert des.c.den == pytest.approx([1.0, 20.0, 0.0])
    # and the synthesized gain for T0 = 100/(s^2+20s+100) is 100/2.835 = 35.27 (eq. 19's 158.7 is 4.5x that)
    assert des.gain_synthesized == pytest.approx(100 / 2.835)
    assert des.gain / des.gain_synthesized == pytest.approx(4.5, rel=1e-3)
    assert des.checks["discrete"]["stable"]


def test_actuator_inversion_cancels_the_swashplate():
    """inversion(s) * a/(s+a) = lambda/(s+lambda): a displacement step is reached with the lambda time constant."""
    dt = 1e-3
    a, lam = 5.5556, 300.0
    inv = ActuatorInversion(a, lam, dt)
    phi = 1 - math.exp(-a * dt)
    d = 0.0
    out = []
    for _ in range(200):
        u = inv.step(0.5)
        d += phi * (u - d)
        out.append(d)
    # after 5/lambda (17 ms) the swashplate is within a few % of 0.5; without inversion it would be at 9 %
    assert out[int(5 / lam / dt)] == pytest.approx(0.5, rel=0.05)
    assert out[-1] == pytest.approx(0.5, rel=1e-3)


def test_slow_pole_design_moves_the_mechanical_pole_and_keeps_the_pid_form():
    """Pole placement: the closed loop's poles are the actuator pole, slow_pole_rad_s and the T0 pair; with
    slow_pole = the model's own slow pole it is exactly the cancelling (Youla) design."""
    cfg = Config()
    m = cfg.controller.feedback.model
    des = design_of(cfg)
    char = np.polyadd(np.polymul(des.c.den, des.model.den), np.polymul(des.c.num, des.model.num))
    wn = cfg.controller.feedback.omega_n_rad_s
    want = sorted([-m.p1, -cfg.controller.feedback.slow_pole_rad_s, -wn, -wn])
    assert sorted(np.roots(char).real) == pytest.approx(want, rel=1e-4, abs=1e-3)
    assert des.checks["discrete"]["stable"] and des.checks["discrete"]["phase_margin_deg"] > 60
    youla = design_of(load_config(sets=["controller.feedback.slow_pole_rad_s=null"]))
    same = design_of(load_config(sets=[f"controller.feedback.slow_pole_rad_s={m.p2}"]))
    assert same.c.num == pytest.approx(youla.c.num, rel=1e-9) and same.c.den == pytest.approx(youla.c.den, rel=1e-9)


def test_slow_pole_design_rejects_a_torque_disturbance_without_the_slow_tail():
    """Speed response to a step torque disturbance at the plant input, P / (1 + C P): the cancelling design
    keeps the 0.3 rad/s pole (a tail over seconds); with the slow pole at 5 rad/s it is gone within 2 s, and the
    peak speed error is half as large."""
    def response(sets):
        des = design_of(load_config(sets=sets))
        p, c = des.plant_ol, des.c
        num = np.polymul(p.num, c.den)
        den = np.polyadd(np.polymul(p.den, c.den), np.polymul(p.num, c.num))
        t = np.linspace(0.0, 3.0, 30001)
        _, y = signal.step((num, den), T=t)
        peak = float(np.max(np.abs(y)))
        return peak, float(np.max(np.abs(y[t >= 2.0]))) / peak

    peak, tail = response([])
    peak_youla, tail_youla = response(["controller.feedback.slow_pole_rad_s=null"])
    assert tail < 0.01 and tail_youla > 0.3
    assert peak < 0.6 * peak_youla


def test_model_inversion_equals_a_first_order_lag_and_is_time_optimal_when_saturated():
    dt, a, lam = 1e-3, 5.6028, 300.0
    phi = 1.0 - math.exp(-a * dt)
    # unsaturated: the swashplate (the same first order) follows D through an exact lag at lambda
    inv = ModelInversion(a, lam, dt, -1.0, 1.0)
    x = 0.0
    for k in range(1, 100):
        u = inv.step(0.01)  # 0.01 x 46 overdrive: inside the limits
        x += phi * (u - x)
        assert x == pytest.approx(0.01 * (1.0 - math.exp(-lam * k * dt)), rel=1e-9, abs=1e-14)
    # saturated: a step to 0.6 holds U at 1 until the swashplate is there: the time-optimal arrival
    # (1/a) ln(1 / 0.4); the Tustin filter of eq. 16 lets its overdrive die with lambda and arrives later
    def arrival(inv):
        x, k = 0.0, 0
        while x < 0.6 * 0.98 and k < 5000:
            x += phi * (min(1.0, max(-1.0, inv.step(0.6))) - x)
            k += 1
        return k * dt

    t_opt = math.log(1.0 / (1.0 - 0.6 * 0.98)) / a
    assert arrival(ModelInversion(a, lam, dt, -1.0, 1.0)) == pytest.approx(t_opt, abs=2 * dt)
    assert arrival(ActuatorInversion(a, lam, dt)) > 1.5 * t_opt


def test_bumpless_start():
    cfg = Config()
    ctl = Controller.from_config(cfg)
    t_drag = RoadLoad.from_config(cfg.vehicle).torque(100.0)  # cruising: the vehicle torque just holds the road load
    ctl.reset(100.0, t_drag, cfg.rig.dp_nominal_pa)
    u = ctl.step(100.0, t_drag, cfg.rig.dp_nominal_pa).u
    assert ctl.last.w_v == pytest.approx(100.0, abs=1e-6)
    assert abs(ctl.last.u_fb) < 1e-6
    # the swashplate is at the safe command (0) when the controller takes over: the model inversion moves it to
    # D at the limit from the first tick; told that it is already at D, it holds D
    d = ctl.ff.d_cmd
    assert d < 0 and u == cfg.controller.limits.u_min
    ctl.reset(100.0, t_drag, cfg.rig.dp_nominal_pa, u_now=d)
    assert ctl.step(100.0, t_drag, cfg.rig.dp_nominal_pa).u == pytest.approx(d * ctl.theta[0], abs=1e-6)
    # eq. 16's Tustin filter starts at its steady state on D
    tus = Controller.from_config(load_config(sets=["controller.feedforward.inversion=tustin"]))
    tus.reset(100.0, t_drag, cfg.rig.dp_nominal_pa)
    assert tus.step(100.0, t_drag, cfg.rig.dp_nominal_pa).u == pytest.approx(tus.ff.d_cmd * tus.theta[0], abs=1e-6)
    # paper structure: r starts at w, so the inner P term is ~0
    lit = Controller.from_config(load_config(LITERAL))
    lit.reset(100.0, 30.0, 1.45e7)
    lit.step(100.0, 30.0, 1.45e7).u
    assert abs(lit.last.u_fb) < 1e-3


def test_saturation_anti_windup_and_nonfinite():
    cfg = load_config(sets=["controller.limits.u_max=0.2", "controller.limits.u_min=-0.2"])
    ctl = Controller.from_config(cfg)
    ctl.reset(100.0, 0.0, cfg.rig.dp_nominal_pa)
    for _ in range(2000):  # shaft far too slow: feedback wants +U, limit holds it
        u = ctl.step(50.0, 0.0, cfg.rig.dp_nominal_pa).u
        assert -0.2 <= u <= 0.2
    assert ctl.flags & 1
    xi_wound = ctl.fb.xi
    ctl2 = Controller.from_config(load_config(sets=["controller.limits.u_max=0.2", "controller.limits.u_min=-0.2", "controller.feedback.anti_windup=false"]))
    ctl2.reset(100.0, 0.0, cfg.rig.dp_nominal_pa)
    for _ in range(2000):
        ctl2.step(50.0, 0.0, cfg.rig.dp_nominal_pa).u
    assert abs(xi_wound) < 0.05 * abs(ctl2.fb.xi)  # the integrator did not run away
    assert ctl.step(float("nan"), 0.0, 1e7).u == cfg.controller.limits.safe_u
    assert ctl.step(100.0, float("inf"), 1e7).u == cfg.controller.limits.safe_u


def test_saturation_recovery_never_latches_the_clamp():
    """While U is clamped the feedback does not see the error grow further into the clamp -- but a reversed
    error must reach it at once: a shaft that was too slow and then overshoots must get U off the upper
    limit (holding the onset error would keep U clamped whatever the shaft does)."""
    cfg = Config()
    ctl = Controller.from_config(cfg)
    dp = cfg.rig.dp_nominal_pa
    ctl.reset(100.0, 0.0, dp)
    for _ in range(50):  # shaft far below w_v: the feedback drives U to its upper limit
        u = ctl.step(95.0, 0.0, dp).u
    assert u == cfg.controller.limits.u_max and ctl.flags & 1
    # the shaft speeds up slowly (no torque-observer kick) through w_v and beyond: U leaves the clamp as the
    # error falls, and is negative by the time the shaft is 2 rad/s too fast
    k_off = None
    for k in range(1, 701):
        w = 95.0 + 0.01 * k
        u = ctl.step(w, 0.0, dp).u
        if k_off is None and u < cfg.controller.limits.u_max:
            k_off = k
    assert k_off is not None and 95.0 + 0.01 * k_off < ctl.last.w_v + 1.0, (k_off, ctl.last.w_v)
    assert w > ctl.last.w_v + 1.5 and u < 0.0, (w, ctl.last.w_v, u)


def test_saturation_recovery_holds_from_each_clamps_own_onset():
    """A clamp after an earlier one starts its hold from its own error, not the old clamp's: a shaft too slow
    (upper clamp), back to w_v, then too fast (lower clamp) must see the feedback keep pushing U down.
    The speed steps here are instantaneous: with the feedback's speed low-pass (docs/controller.md#noise-aware-layer) the clamp is reached while
    the filtered error is still arriving and the hold takes that smaller error (the recovery then hands it back
    over ~recovery_tau_s); this test is about the hold logic, so it runs on the raw speed."""
    cfg = Config()
    ctl = Controller.from_config(cfg)
    dp = cfg.rig.dp_nominal_pa
    ctl.reset(100.0, 0.0, dp)
    w = 100.0
    for _ in range(30):  # too slow: upper clamp
        ctl.step(w - 5.0, 0.0, dp).u
    assert ctl.flags & 1
    for _ in range(3000):  # the shaft follows w_v again: the clamp is left, the recovery done
        ctl.step(ctl.last.w_v, 0.0, dp).u
    assert not ctl.flags & 3 and ctl.recovery.delta == 0.0
    low = []
    for _ in range(30):  # too fast: lower clamp; the feedback keeps asking for less U, never more
        ctl.step(ctl.last.w_v + 5.0, 0.0, dp).u
        low.append((ctl.flags & 2, ctl.last.u_fb))
    assert low[-1][0] and all(ufb < 0.0 for _, ufb in low[1:]), low[:5]


def test_sign_convention_vehicle_driving_dyno_absorbs():
    """Vehicle accelerating (T_veh > 0): T_meas > 0, T̂ > 0, the dyno absorbs (U < 0, T_dyno < 0) and w_v rises."""
    from vvdyno_rt.offline import sim
    from vvdyno_rt.config import PlantConfig

    cfg = Config()
    pc = PlantConfig()
    res = sim.run(cfg, pc, duration_s=40.0)
    s = res.samples
    acc = s["t_veh_true_nm"] > 30  # the driver pulls away from the first stop
    assert acc.sum() > 500
    assert np.all(s["t_meas_nm"][acc] > 0)
    assert np.all(s["t_veh_hat_nm"][acc] > 0)
    assert np.mean(s["u"][acc] < 0) > 0.95  # (the inversion may briefly lift U while T_veh falls fast)
    assert np.all(s["t_dyno_true_nm"][acc] < 0)
    assert np.mean(np.gradient(s["w_v_rad_s"])[acc] > 0) > 0.95


def test_sign_convention_flipped_cell_gives_same_run():
    """A cell wired the other way (plant sign -1) is undone by controller.sensors.torque_sign = -1."""
    from vvdyno_rt.offline import sim
    from vvdyno_rt.config import PlantConfig

    a = sim.run(Config(), PlantConfig(), duration_s=20.0).samples
    pc = PlantConfig()
    pc.torque_cell.sign = -1
    b = sim.run(load_config(sets=["controller.sensors.torque_sign=-1"]), pc, duration_s=20.0).samples
    assert np.array_equal(a["t_meas_nm"], -b["t_meas_nm"])
    assert np.allclose(a["u"], b["u"], atol=1e-9)
    # and NOT undoing it is caught by physics: the estimate flips sign and tracking collapses
    c = sim.run(Config(), pc, duration_s=20.0).metrics
    assert c["speed_track_rms_rpm"] > 10 * sim.run(Config(), PlantConfig(), duration_s=20.0).metrics["speed_track_rms_rpm"]


@pytest.mark.parametrize("prewarp", [None, 10.0, 100.0])
def test_discretization_helpers_equal_scipy_signal(prewarp):
    """design.zoh_tf / tustin_tf (written on scipy.linalg to keep scipy.signal out of the daemon) = scipy.signal."""
    from vvdyno_rt.control.design import tustin_tf, zoh_tf

    dt = 1e-3
    cases = [Tf([2835.0], [1.0, 5.9, 1.665]), Tf([0.03527, 0.2081, 0.05874], [1.0, 20.0, 0.0]),
             Tf([3.0, 1.0], [1.0, 4.0, 3.0]), Tf([300.0 / 5.6, 300.0], [1.0, 300.0])]
    for t in cases:
        n, d, _ = signal.cont2discrete((t.num, t.den), dt, method="zoh")
        z = zoh_tf(t, dt)
        assert np.allclose(np.trim_zeros(np.atleast_2d(n)[0], "f"), z.num, rtol=1e-7, atol=1e-12)
        assert np.allclose(d, z.den, rtol=1e-9)
        fs = 1 / dt if prewarp is None else prewarp / (2 * math.tan(prewarp * dt / 2))
        bn, bd = signal.bilinear(t.num, t.den, fs=fs)
        tt = tustin_tf(t, dt, prewarp)
        assert np.allclose(bn, tt.num, rtol=1e-9, atol=1e-15) and np.allclose(bd, tt.den, rtol=1e-9)


def test_design_includes_the_speed_filter_in_the_margins():
    """The feedback's speed low-pass is in the loop: it costs phase at the crossover, and `design` shows that."""
    with_f = design_of(load_config(sets=["controller.sensors.speed_filter_rad_s=300"])).checks["discrete"]
    without = design_of(Config()).checks["discrete"]
    assert with_f["phase_margin_deg"] < without["phase_margin_deg"] - 5
