"""Saturation recovery: while U is clamped the feedback does not see the speed error grow further into the
clamp; the offset it was spared (delta) is handed back once U is free -- decaying with recovery_tau_s, at most
recovery_torque_nm of extra dyno torque per tick, unless that would take longer than recovery_max_tau_s (a
full tip-in the swashplate could not follow is never handed back slower than that).
"""

from __future__ import annotations

import math

from vvdyno_rt.flags import FLAG_SAT_HIGH, SATURATED


class SaturationRecovery:
    __slots__ = ("on", "keep", "step_max", "slow", "delta", "hold", "direction")

    def __init__(self, tau_s: float, torque_nm: float | None, max_tau_s: float, j_shaft: float, dt: float):
        self.on = tau_s > 0.0
        self.keep = math.exp(-dt / tau_s) if self.on else 0.0
        self.step_max = (torque_nm * dt / j_shaft) if torque_nm else math.inf  # rad/s per tick
        self.slow = dt / max_tau_s
        self.reset()

    def reset(self) -> None:
        self.delta = 0.0
        self.hold: float | None = None
        self.direction = 0  # which clamp the hold belongs to (FLAG_SAT_HIGH / FLAG_SAT_LOW)

    def error(self, e: float, last_flags: int) -> float:
        """The speed error the feedback sees this tick, given the raw error e and the last tick's flags."""
        if not self.on:
            return e
        sat = last_flags & SATURATED
        if sat:  # clamped last tick: the feedback does not see the error grow further into the clamp
            if self.hold is None or sat != self.direction:  # a new clamp (or the other one): hold from here
                self.hold = e + self.delta
                self.direction = sat
            hold = self.hold
            # at the upper clamp a larger e would only push U further up: held there; a smaller (or reversed)
            # error goes through, so the feedback can always leave the clamp (no latch)
            e_fb = (e if e < hold else hold) if sat & FLAG_SAT_HIGH else (e if e > hold else hold)
            self.delta = e_fb - e
        else:
            self.hold = None  # the next clamp holds from its own onset
            if self.delta != 0.0:
                d = self.delta * (1.0 - self.keep)
                st = self.step_max
                big = abs(self.delta) * self.slow
                if big > st:
                    st = big
                d = st if d > st else -st if d < -st else d
                self.delta = 0.0 if abs(self.delta - d) < 1e-4 else self.delta - d  # rad/s: done
        return e + self.delta

    @property
    def active(self) -> bool:
        return self.delta != 0.0
