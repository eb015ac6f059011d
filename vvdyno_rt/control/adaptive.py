"""Adaptive feedforward torque gain, one per quadrant ([0] pumping: U_ff w < 0, [1] motoring): a normalized
gradient step moves the feedback's steady share into the feedforward (theta' U_ff0 = theta U_ff0 + u_fb), so a
wrong K or a mode-dependent efficiency stops costing tracking. Bounded to adapt_limits; rate 0 disables.
"""

from __future__ import annotations


class AdaptiveGain:
    __slots__ = ("gain", "lo", "hi", "theta")

    def __init__(self, rate_per_s: float, limits: tuple[float, float], dt: float):
        self.gain = rate_per_s * dt
        self.lo, self.hi = limits
        self.theta = [1.0, 1.0]

    def reset(self) -> None:
        self.theta = [1.0, 1.0]

    def scale(self, u_ff: float, u_fb: float, w: float) -> float:
        """U_ff scaled by its quadrant's gain; the gain takes one step towards the feedback's share."""
        if not self.gain:
            return u_ff
        q = 0 if u_ff * w < 0.0 else 1
        u_ff *= self.theta[q]
        th = self.theta[q] + self.gain * u_fb * u_ff / (u_ff * u_ff + 1e-4)
        self.theta[q] = self.lo if th < self.lo else self.hi if th > self.hi else th
        return u_ff
