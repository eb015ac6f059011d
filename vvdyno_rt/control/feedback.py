"""The discrete feedback C(z) with anti-windup, in both structures of docs/controller.md#structures.

C(s) = g [1 + ki / s + kf / (s + c)], each term by Tustin with the design's pre-warp
(s -> kt (z - 1) / (z + 1)), so the sum equals the Tustin image of C exactly.
  series: u_fb = C (w_v - w)
  paper:  r = C (w_v - w), u_fb = Kp (r - w); started bumpless with r = w.
Anti-windup: clamping -- while U is clamped (either limit) the integrator holds. (Integrating "out of" the
clamp let it wind up the other way whenever the feedforward held U at a limit: a property test found it.)
"""

from __future__ import annotations

from vvdyno_rt.control.design import FeedbackDesign, boost_tf


class Feedback:
    __slots__ = ("g", "gki", "gkf", "kt", "fa", "fb", "paper", "kp", "anti_windup", "xi", "xf", "e1", "xi_prev", "r", "e",
                 "bb0", "bb2", "ba1", "ba2", "bx1", "bx2", "by1", "by2", "boost")

    def __init__(self, des: FeedbackDesign, anti_windup: bool = True):
        self.g = des.gain
        self.gki = des.gain * des.ki
        self.gkf = des.gain * des.kf
        kt = des.k_tustin
        c = des.pole_c
        self.kt = kt
        self.fa = (kt - c) / (kt + c)
        self.fb = 1.0 / (kt + c)
        self.paper = des.structure == "paper"
        self.kp = des.kp_inner
        self.anti_windup = anti_windup
        self.xi = 0.0
        self.xf = 0.0
        self.e1 = 0.0
        self.xi_prev = 0.0
        self.r = 0.0
        self.e = 0.0
        # the band boost (design.boost_tf) H = 1 + G: the tick runs e + G(e), G = (num - den) / den. Tustin pre-warped
        # at the centre leaves num and den the same z^-1 term, so G has none
        self.boost = bool(des.boost_hz)
        self.bb0 = self.bb2 = self.ba1 = self.ba2 = 0.0
        if self.boost:
            bt = boost_tf(des, des.dt)
            (n0, _n1, n2), (_one, a1, a2) = bt.num, bt.den
            self.bb0, self.bb2, self.ba1, self.ba2 = n0 - 1.0, n2 - a2, a1, a2
        self.bx1 = self.bx2 = self.by1 = self.by2 = 0.0

    def reset(self, w: float) -> None:
        self.xf = 0.0
        self.e1 = 0.0
        self.e = 0.0
        # paper structure: C's integrator holds r = w, so the inner P term starts at zero
        self.xi = (w / self.gki) if (self.paper and self.gki) else 0.0
        self.xi_prev = self.xi
        self.r = w if self.paper else 0.0
        self.bx1 = self.bx2 = self.by1 = self.by2 = 0.0

    def step(self, e: float, w: float, boost: bool = True) -> float:
        if self.boost:  # e + k BP(e): the band-pass part by its own biquad (no DC: it cannot wind up)
            if boost:
                y = self.bb0 * e + self.bb2 * self.bx2 - self.ba1 * self.by1 - self.ba2 * self.by2
                self.bx2, self.bx1 = self.bx1, e
                self.by2, self.by1 = self.by1, y
                e = e + y
            else:  # off while U is clamped or the recovery hands an error back; it starts again from rest
                self.bx1 = self.bx2 = self.by1 = self.by2 = 0.0
        s = e + self.e1
        self.xi_prev = self.xi
        self.xi = self.xi + s / self.kt
        self.xf = self.fa * self.xf + self.fb * s
        self.e1 = e
        self.e = e
        out = self.g * e + self.gki * self.xi + self.gkf * self.xf
        if self.paper:
            self.r = out
            return self.kp * (out - w)
        return out

    def saturated(self, direction: float) -> None:
        """Called when U was clamped (direction > 0 at the upper limit, < 0 at the lower one): the integrator holds."""
        if self.anti_windup:
            self.xi = self.xi_prev
