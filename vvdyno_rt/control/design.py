"""Feedback synthesis by affine (Youla) parameterization, discretization and the closed-loop checks.

For a stable second-order model M(s) = k / (s^2 + d1 s + d0) and the target
T0(s) = wn^2 / (s^2 + 2 zeta wn s + wn^2):
    Q = T0 / M,   C = Q / (1 - Q M) = T0 / (M (1 - T0)) = (wn^2 / k) (s^2 + d1 s + d0) / (s (s + 2 zeta wn))
a PID with a filtered D term. Realised as  C = g [1 + ki / s + kf / (s + c)],  c = 2 zeta wn,
g = wn^2 / k (or the override), ki = d0 / c, kf = d1 - c - d0 / c; discretized by Tustin with pre-warp.

That C cancels both model poles, the slow mechanical one (b / J ~ 0.3 rad/s) too: the response to a torque
disturbance at the plant input, M (1 - T0), keeps that pole and decays over seconds. With `slow_pole_rad_s`
set, the same PID form is found by pole placement instead: the closed-loop characteristic polynomial
s (s + c)(s^2 + d1 s + d0) + k (q2 s^2 + q1 s + q0) is made (s + p_fast)(s + slow)(s^2 + 2 zeta wn s + wn^2),
so the actuator pole stays cancelled and the slow pole moves to `slow_pole_rad_s`; the closed loop is then
k q2 (s + z) / ((s + slow)(s^2 + 2 zeta wn s + wn^2)) (unity at DC) and the checks compare against that.

Structures (docs/controller.md#structures):
  series: M = the open-loop model P (eq. 12 / eq. 10), U = U_ff + C (w_v - w).
  paper:  M = Gp of eq. 11 (inner P loop Kp around the open-loop model), r = C (w_v - w),
          U = U_ff + Kp (r - w). As seen by the open-loop plant the controller is Kp (1 + C).
"""

from __future__ import annotations

from vvdyno_rt import errors as _errors

import math
from dataclasses import dataclass, field

import numpy as np
from vvdyno_rt.control.linalg import expm

from vvdyno_rt.control.params import FeedbackParams


DesignError = _errors.DesignError  # defined in vvdyno_rt/errors.py (the CLI catches it from there)


@dataclass
class Tf:
    """A continuous or discrete transfer function num/den (descending powers)."""

    num: list[float]
    den: list[float]
    dt: float | None = None  # None: continuous

    def __call__(self, x: complex | np.ndarray) -> complex | np.ndarray:
        return np.polyval(self.num, x) / np.polyval(self.den, x)

    def freq(self, w: np.ndarray) -> np.ndarray:
        x = np.exp(1j * w * self.dt) if self.dt else 1j * w
        return self(x)

    def __mul__(self, other: Tf) -> Tf:
        return Tf(list(np.polymul(self.num, other.num)), list(np.polymul(self.den, other.den)), self.dt or other.dt)

    def __add__(self, other: Tf) -> Tf:
        num = np.polyadd(np.polymul(self.num, other.den), np.polymul(other.num, self.den))
        return Tf(list(num), list(np.polymul(self.den, other.den)), self.dt or other.dt)

    def feedback(self) -> Tf:
        """L / (1 + L)."""
        return Tf(list(self.num), list(np.polyadd(self.den, self.num)), self.dt)

    def poles(self) -> np.ndarray:
        return np.roots(self.den)

    def as_dict(self) -> dict:
        return {"num": [float(x) for x in self.num], "den": [float(x) for x in self.den], "dt": self.dt}


def tf_str(t: Tf, var: str = "s") -> str:
    def poly(c: list[float]) -> str:
        c = [float(x) for x in c]
        n = len(c) - 1
        terms = []
        for i, a in enumerate(c):
            p = n - i
            if abs(a) < 1e-12:
                continue
            mag = f"{abs(a):.6g}"
            if p == 0:
                t_ = mag
            else:
                v = var if p == 1 else f"{var}^{p}"
                t_ = v if abs(abs(a) - 1) < 1e-12 else f"{mag} {v}"
            terms.append(("- " if a < 0 else "+ ") + t_)
        s = " ".join(terms) or "0"
        return s[2:] if s.startswith("+ ") else "-" + s[2:] if s.startswith("- ") else s

    return f"({poly(t.num)}) / ({poly(t.den)})"


# The two conversions below are scipy.signal's cont2discrete(method="zoh") and bilinear(), written on
# scipy.linalg: importing scipy.signal costs ~1.2 s (measured) in every daemon start (~20 s in the QEMU guest),
# for two calls at start-up. tests/test_control_physics.py checks both against scipy.signal.
def _tf2ss(num: list[float], den: list[float]) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Controllable canonical form of a proper SISO transfer function."""
    den = np.asarray(den, float)
    num = np.asarray(num, float)
    a0 = den[0]
    den = den / a0
    num = np.concatenate([np.zeros(len(den) - len(num)), num]) / a0
    n = len(den) - 1
    d = float(num[0])
    b = num[1:] - d * den[1:]  # strictly proper remainder
    A = np.zeros((n, n))
    A[0, :] = -den[1:]
    A[1:, :-1] = np.eye(n - 1)
    B = np.zeros((n, 1))
    B[0, 0] = 1.0
    C = b.reshape(1, n)
    return A, B, C, d


def _ss2tf(A: np.ndarray, B: np.ndarray, C: np.ndarray, d: float) -> tuple[np.ndarray, np.ndarray]:
    den = np.poly(A)
    num = np.poly(A - B @ C) + (d - 1.0) * den
    return num, den


def zoh_tf(t: Tf, dt: float) -> Tf:
    A, B, C, d = _tf2ss(t.num, t.den)
    n = A.shape[0]
    M = np.zeros((n + 1, n + 1))
    M[:n, :n] = A
    M[:n, n:] = B
    E = expm(M * dt)
    num, den = _ss2tf(E[:n, :n], E[:n, n:], C, d)
    num = np.where(np.abs(num) < 1e-14 * max(1.0, float(np.max(np.abs(num)))), 0.0, num)
    num = np.trim_zeros(num, "f") if np.any(num) else num
    return Tf(list(num), list(den), dt)


def _bilinear(num: list[float], den: list[float], k: float) -> tuple[np.ndarray, np.ndarray]:
    """Substitute s = k (z - 1) / (z + 1) and normalize: num(z) / den(z), den[0] = 1."""
    n = max(len(num), len(den)) - 1
    zm1 = np.poly1d([1.0, -1.0])
    zp1 = np.poly1d([1.0, 1.0])

    def sub(c: list[float]) -> np.ndarray:
        c = [float(x) for x in c]  # a numpy scalar times a poly1d is an ndarray, not a poly1d
        m = len(c) - 1
        out = np.poly1d([0.0])
        for i, ci in enumerate(c):
            p = m - i  # power of s
            out = out + ci * (k**p) * (zm1**p) * (zp1 ** (n - p))
        return np.atleast_1d(out.coeffs).astype(float)

    bz, az = sub(num), sub(den)
    bz = np.concatenate([np.zeros(n + 1 - len(bz)), bz])
    az = np.concatenate([np.zeros(n + 1 - len(az)), az])
    return bz / az[0], az / az[0]


def tustin_tf(t: Tf, dt: float, prewarp: float | None) -> Tf:
    k = 2.0 / dt
    if prewarp:
        k = prewarp / math.tan(prewarp * dt / 2.0)
    num, den = _bilinear(t.num, t.den, k)
    return Tf(list(num), list(den), dt)


@dataclass
class FeedbackDesign:
    structure: str
    model: Tf  # M(s): what C is designed around (P or Gp)
    plant_ol: Tf  # the open-loop model P(s), U -> w
    target: Tf  # T0(s)
    c: Tf  # C(s)
    gain: float  # g actually used
    gain_synthesized: float  # wn^2 / k
    ki: float
    kf: float
    pole_c: float
    kp_inner: float  # paper structure only (0 for series)
    dt: float
    prewarp: float
    k_tustin: float  # the s -> k_tustin (z-1)/(z+1) factor
    c_discrete: Tf = field(default=None)  # type: ignore[assignment]
    checks: dict = field(default_factory=dict)
    speed_filter_rad_s: float | None = None  # the first-order low-pass on the speed the feedback sees (sensors.*)
    boost_hz: float | None = None  # the band boost on the speed error (boost_tf); None: off
    boost_q: float = 0.7
    boost_gain: float = 1.0

    def summary(self) -> dict:
        d = {
            "structure": self.structure,
            "model": {**self.model.as_dict(), "text": tf_str(self.model)},
            "plant_open_loop": {**self.plant_ol.as_dict(), "text": tf_str(self.plant_ol)},
            "target_T0": {**self.target.as_dict(), "text": tf_str(self.target)},
            "C": {
                **self.c.as_dict(),
                "text": f"{self.gain:.6g} * " + tf_str(Tf([x / self.gain for x in self.c.num], self.c.den)),
                "gain": self.gain,
                "gain_synthesized": self.gain_synthesized,
                "pid_form": {"g": self.gain, "ki": self.ki, "kf": self.kf, "filter_pole_rad_s": self.pole_c},
            },
            "C_discrete": {**self.c_discrete.as_dict(), "method": "tustin", "prewarp_rad_s": self.prewarp},
            "kp_inner": self.kp_inner,
            "boost": None if not self.boost_hz else {
                "hz": self.boost_hz, "q": self.boost_q, "gain": self.boost_gain,
                "text": tf_str(boost_tf(self, None)), "method": "tustin", "prewarp_rad_s": 2.0 * math.pi * self.boost_hz},
            "checks": self.checks,
        }
        return d


def synthesize(fb: FeedbackParams, dt: float, *, delay_samples: int = 1) -> FeedbackDesign:
    """The feedback from its parameters (control/from_config.py design() takes them from a Config)."""
    wn, zeta = fb.omega_n_rad_s, fb.zeta
    mk, mp1, mp2 = fb.model_k, fb.model_p1, fb.model_p2
    plant_ol = Tf([mk], [1.0, mp1 + mp2, mp1 * mp2])
    if fb.structure == "series":
        k, d1, d0 = mk, mp1 + mp2, mp1 * mp2
        kp_inner = 0.0
    else:
        k = fb.inner_model_num
        d1, d0 = fb.inner_model_den
        kp_inner = fb.kp_inner
    model = Tf([k], [1.0, d1, d0])
    c_pole = 2.0 * zeta * wn
    g_syn = wn * wn / k
    g = fb.gain_override if fb.gain_override is not None else g_syn
    ki = d0 / c_pole
    kf = d1 - c_pole - d0 / c_pole
    c_tf = Tf([g, g * d1, g * d0], [1.0, c_pole, 0.0])
    target = Tf([wn * wn], [1.0, c_pole, wn * wn])
    slow_pole = fb.slow_pole_rad_s
    if slow_pole is not None:
        disc = d1 * d1 - 4.0 * d0
        if disc < 0.0:
            raise DesignError(
                f"controller.feedback.slow_pole_rad_s: the model's poles are complex (s^2 + {d1:g} s + {d0:g}); "
                "there is no slow real pole to move -- set slow_pole_rad_s: null")
        p_fast = 0.5 * (d1 + math.sqrt(disc))
        # pole placement: s (s + r)(s^2 + d1 s + d0) + k (q2 s^2 + q1 s + q0)
        #               = (s + p_fast)(s + slow_pole)(s^2 + 2 zeta wn s + wn^2)
        ch = np.polymul(np.polymul([1.0, p_fast], [1.0, slow_pole]), [1.0, c_pole, wn * wn])
        r = float(ch[1] - d1)
        q2 = float(ch[2] - r * d1 - d0) / k
        q1 = float(ch[3] - r * d0) / k
        q0 = float(ch[4]) / k
        if r <= 0.0 or q2 <= 0.0:
            raise DesignError(
                f"controller.feedback.slow_pole_rad_s={slow_pole:g}: no proper stable controller "
                f"(filter pole {r:.4g}, gain {q2:.4g}); choose a slow pole below omega_n")
        # C = (q2 s^2 + q1 s + q0) / (s (s + r)) = g [1 + ki / s + kf / (s + r)]; C's zeros are p_fast and z
        z = q0 / (q2 * p_fast)
        c_pole, g, g_syn = r, q2, q2
        ki = q0 / r / q2
        kf = (q1 - q2 * r - q0 / r) / q2
        c_tf = Tf([q2, q1, q0], [1.0, r, 0.0])
        # the closed loop C M / (1 + C M) with (s + p_fast) cancelled: k q2 (s + z) / ((s + slow)(s^2 + ...))
        target = Tf([k * q2, k * q2 * z], list(np.polymul([1.0, slow_pole], [1.0, 2.0 * zeta * wn, wn * wn])))
    prewarp = fb.prewarp_rad_s or wn
    nyquist = math.pi / dt
    if not prewarp < nyquist:
        raise DesignError(
            f"controller.feedback: the Tustin pre-warp frequency {prewarp:g} rad/s (omega_n unless prewarp_rad_s is set) "
            f"must be below the Nyquist frequency {nyquist:.4g} rad/s of loop.rate_hz={1 / dt:g}; "
            "lower omega_n_rad_s or raise loop.rate_hz")
    k_t = prewarp / math.tan(prewarp * dt / 2.0)
    des = FeedbackDesign(
        structure=fb.structure, model=model, plant_ol=plant_ol, target=target, c=c_tf, gain=g,
        gain_synthesized=g_syn, ki=ki, kf=kf, pole_c=c_pole, kp_inner=kp_inner, dt=dt, prewarp=prewarp, k_tustin=k_t,
        speed_filter_rad_s=fb.speed_filter_rad_s, boost_hz=fb.boost_hz, boost_q=fb.boost_q, boost_gain=fb.boost_gain,
    )
    if fb.boost_hz and not 2.0 * math.pi * fb.boost_hz < nyquist:
        raise DesignError(f"controller.feedback.boost_hz={fb.boost_hz:g} must be below the Nyquist frequency "
                          f"{0.5 / dt:g} Hz of loop.rate_hz={1 / dt:g}")
    des.c_discrete = tustin_tf(c_tf, dt, prewarp)
    des.checks = closed_loop_checks(des, delay_samples=delay_samples)
    return des


def boost_tf(des: FeedbackDesign, dt: float | None) -> Tf:
    """The band boost on the speed error, 1 + k BP(s) = (s^2 + (1 + k) bw s + w0^2) / (s^2 + bw s + w0^2),
    w0 = 2 pi boost_hz, bw = w0 / boost_q: gain 1 + k at w0, 1 at DC and far above. dt: Tustin pre-warped at w0 (what
    Feedback runs); None: continuous. 1 when off."""
    if not des.boost_hz:
        return Tf([1.0], [1.0], dt)
    w0 = 2.0 * math.pi * des.boost_hz
    bw = w0 / des.boost_q
    t = Tf([1.0, (1.0 + des.boost_gain) * bw, w0 * w0], [1.0, bw, w0 * w0])
    return t if dt is None else tustin_tf(t, dt, w0)


def effective_controller(des: FeedbackDesign, c: Tf) -> Tf:
    """The controller as seen by the open-loop plant (from -w to U), the band boost (if any) included."""
    c = c * boost_tf(des, c.dt)
    if des.structure == "series":
        return c
    one = Tf([1.0], [1.0], c.dt)
    return Tf([des.kp_inner], [1.0], c.dt) * (one + c)


def closed_loop_checks(des: FeedbackDesign, *, delay_samples: int = 1) -> dict:
    freqs = np.array([0.1, 0.5, 1.0, 2.0, 5.0, 10.0, 20.0, 50.0])
    # continuous: C M / (1 + C M) against T0 (exact by construction when the gain is not overridden)
    cm = des.c * des.model
    t_cl = cm.feedback()
    err = np.abs(t_cl.freq(freqs) - des.target.freq(freqs)) / np.abs(des.target.freq(freqs))
    # discrete C against continuous C below 100 rad/s
    fgrid = np.logspace(-1, 2, 60)
    c_err = np.abs(des.c_discrete.freq(fgrid) - des.c.freq(fgrid)) / np.abs(des.c.freq(fgrid))
    # continuous margins of the loop the open-loop plant sees (with the speed low-pass, if any)
    l_cont = effective_controller(des, des.c) * des.plant_ol
    if des.speed_filter_rad_s:
        l_cont = l_cont * Tf([des.speed_filter_rad_s], [1.0, des.speed_filter_rad_s])
    gm_c, pm_c, wc_c = margins(l_cont, None)
    # discrete loop: ZOH plant, Tustin C, measurement delay, the speed low-pass
    l_disc = discrete_loop(des, delay_samples)
    char = np.polyadd(l_disc.den, l_disc.num)
    poles = np.roots(char)
    gm_d, pm_d, wc_d = margins(l_disc, des.dt)
    return {
        "closed_loop_vs_T0_max_rel_err": float(err.max()),
        "closed_loop_vs_T0_at_rad_s": {f"{w:g}": float(e) for w, e in zip(freqs, err)},
        "c_discrete_vs_continuous_max_rel_err_below_100_rad_s": float(c_err.max()),
        "continuous": {"gain_margin_db": gm_c, "phase_margin_deg": pm_c, "crossover_rad_s": wc_c},
        "discrete": {
            "delay_samples": delay_samples,
            "gain_margin_db": gm_d,
            "phase_margin_deg": pm_d,
            "crossover_rad_s": wc_d,
            "closed_loop_poles": [[float(p.real), float(p.imag)] for p in poles],
            "max_pole_radius": float(np.max(np.abs(poles))),
            "stable": bool(np.all(np.abs(poles) < 1.0)),
        },
    }


def speed_filter_tf(des: FeedbackDesign) -> Tf:
    """y[k] = y[k-1] + g (w[k] - y[k-1]), g = 1 - e^(-w_f dt): g z / (z - (1 - g)); 1 without a filter."""
    if not des.speed_filter_rad_s:
        return Tf([1.0], [1.0], des.dt)
    g = 1.0 - math.exp(-des.speed_filter_rad_s * des.dt)
    return Tf([g, 0.0], [1.0, -(1.0 - g)], des.dt)


def discrete_loop(des: FeedbackDesign, delay_samples: int = 1) -> Tf:
    """L(z): Tustin C (as the open-loop plant sees it) x ZOH plant x measurement delay x the speed low-pass."""
    pd = zoh_tf(des.plant_ol, des.dt)
    delay = Tf([1.0], [1.0] + [0.0] * delay_samples, des.dt)
    return effective_controller(des, des.c_discrete) * pd * delay * speed_filter_tf(des)


def noise_gains(cfg, des: FeedbackDesign, observer, *, f_lo_hz: float = 10.0, delay_samples: int = 1) -> dict:
    """Design-level noise gain: the std of the dyno torque above f_lo_hz that the configured sensor noise
    (controller.sensors.*) makes, through (a) the feedforward: cell -> T_ff filter -> eq. 15 -> inversion + swashplate
    (a first-order lag at lambda) and (b) the feedback: encoder -> speed low-pass -> C -> swashplate -> K; both
    closed by the speed loop's sensitivity S = 1 / (1 + L). Times J_veh / J_shaft: the torque the vehicle's side of
    the shaft would need on the road for the motion it makes (the eq. 5 error it causes above the loop's bandwidth)."""
    from vvdyno_rt.units import RPM_RAD_S
    from vvdyno_rt.control.from_config import actuator as actuator_params

    dt = des.dt
    sens = cfg.controller.sensors
    k, a, _b = actuator_params(cfg)
    lam = cfg.controller.feedforward.lambda_rad_s
    c_veh = 1.0 - cfg.rig.j_shaft_kgm2 / cfg.vehicle.j_veh_kgm2
    f = np.linspace(f_lo_hz, 0.5 / dt, 4000)
    z = np.exp(2j * np.pi * f * dt)
    s_cl = 1.0 / (1.0 + discrete_loop(des, delay_samples)(z))
    el = math.exp(-lam * dt)
    g_inv = (1.0 - el) / (z - el)  # inversion + swashplate: D -> x through a lag at lambda (exact for the model inversion)
    ea = math.exp(-a * dt)
    act = (1.0 - ea) / (z - ea)  # the swashplate: U -> D
    ad, bd = observer_ff_matrices(observer)
    eye = np.eye(ad.shape[0])
    h_obs = np.array([np.linalg.solve(zi * eye - ad, bd)[1, :] for zi in z])  # (T_meas, w) -> T_ff estimate
    h_t = c_veh * g_inv * h_obs[:, 0] * s_cl
    c_eff = effective_controller(des, des.c_discrete)(z) * speed_filter_tf(des)(z)
    h_w = (k * act * c_eff + c_veh * g_inv * h_obs[:, 1]) * s_cl
    var_t = sens.torque_noise_std_nm**2 + sens.torque_resolution_nm**2 / 12.0
    var_w = (sens.speed_noise_std_rpm**2 + sens.speed_resolution_rpm**2 / 12.0) * RPM_RAD_S**2
    df = f[1] - f[0]
    # white noise of variance v per sample: one-sided PSD 2 v dt per Hz
    std_t = math.sqrt(float(np.sum(np.abs(h_t) ** 2)) * 2.0 * var_t * dt * df)
    std_w = math.sqrt(float(np.sum(np.abs(h_w) ** 2)) * 2.0 * var_w * dt * df)
    tot = math.hypot(std_t, std_w)
    ratio = cfg.vehicle.j_veh_kgm2 / cfg.rig.j_shaft_kgm2
    return {"band_hz": [f_lo_hz, 0.5 / dt], "torque_cell_to_dyno_torque_nm": std_t, "encoder_to_dyno_torque_nm": std_w,
            # the interval estimator (nonlinear) is modelled as the raw reading: its encoder figure is an upper bound
            "encoder_path": "raw reading: an upper bound (interval estimator)" if sens.speed_estimator == "interval"
            else "reading" if not sens.speed_filter_rad_s else "reading, low-passed",
            "dyno_torque_noise_nm": tot, "vehicle_side_equivalent_nm": tot * ratio,
            "gain_cell_to_dyno_torque_at_20_hz": float(abs(np.interp(20.0, f, np.abs(h_t)))),
            "gain_cell_to_dyno_torque_at_100_hz": float(abs(np.interp(100.0, f, np.abs(h_t))))}


def observer_ff_matrices(obs) -> tuple[np.ndarray, np.ndarray]:
    """(A, B) of the filter whose estimate the feedforward uses, inputs (T_meas, w): the state 1 is the torque."""
    slow = getattr(obs, "slow", None)
    if slow is not None:
        return slow.design.ad, slow.design.bd
    n = obs.order
    return np.array(obs._ad).reshape(n, n), np.array(obs._bd).reshape(n, 2)


def margins(loop: Tf, dt: float | None) -> tuple[float | None, float | None, float | None]:
    """Gain margin [dB], phase margin [deg], gain-crossover [rad/s] from a dense frequency sweep."""
    wmax = math.pi / dt * 0.999 if dt else 1e5
    w = np.logspace(-3, math.log10(wmax), 20000)
    L = loop.freq(w)
    mag = np.abs(L)
    ph = np.unwrap(np.angle(L))
    pm = wc = gm = None
    idx = np.where((mag[:-1] >= 1.0) & (mag[1:] < 1.0))[0]
    if idx.size:
        i = idx[0]
        wc = float(w[i])
        pm = float(180.0 + math.degrees(ph[i]))
        pm = (pm + 180.0) % 360.0 - 180.0
    # phase crossover: phase passes -180 deg (mod 360)
    shifted = (ph + math.pi) / (2 * math.pi)
    cross = np.where(np.floor(shifted[:-1]) != np.floor(shifted[1:]))[0]
    if cross.size:
        gms = [-20 * math.log10(mag[i]) for i in cross if mag[i] > 0]
        gm = float(min(gms)) if gms else None
    return gm, pm, wc
