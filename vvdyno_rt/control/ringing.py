"""The cell torque's ringing, and the controller's answer to a driveline mode it rings up.

RingMeter is the supervisor's OSCILLATION statistic (supervisor.py); metrics.py runs the same filter offline
(cell_oscillation_max_nm). ResonanceGuard acts below that fault.

ResonanceGuard (controller.resonance_guard, docs/controller.md#noise-aware-layer): a slow feedforward filter (the noise-aware observer's)
leaves the dyno's side of a compliant shaft free to move at a torsional mode below ~18 Hz, and the loop rings
the mode up; a fast path (eq. 14 at 500 rad/s into a fast inversion) passes the shaft's torque on at once and
holds the mode down, at the price of the cell's noise in the dyno's torque. The guard watches the cell torque in
a band (BandPass: 4th-order Butterworth high- and low-pass, 8-25 Hz by default) for a ringing that holds or grows
(lobes in a row above an amplitude, none much smaller than the one before); then it latches the fallback: the
feedforward takes its torque from the fast eq. 14 observer that has run alongside all along, and the inversion
moves to ``lambda_rad_s`` (the default's 300 rad/s), both blended in over ``blend_s``. It stays latched for the controller's life (the driveline does not change between
two runs). Pure arithmetic: no clock, no I/O.
"""

from __future__ import annotations

import math


def _biquad(kind: str, f_hz: float, inv_q: float, dt: float) -> tuple[float, float, float, float, float]:
    """(b0, b1, b2, a1, a2) of a 2nd-order low- or high-pass section of quality 1 / inv_q, bilinear, pre-warped."""
    c = math.tan(math.pi * f_hz * dt)
    n = 1.0 / (1.0 + inv_q * c + c * c)
    a1, a2 = 2.0 * (c * c - 1.0) * n, (1.0 - inv_q * c + c * c) * n
    if kind == "low":
        return c * c * n, 2.0 * c * c * n, c * c * n, a1, a2
    return n, -2.0 * n, n, a1, a2


def highpass2(f_hz: float, dt: float) -> tuple[float, float, float, float, float]:
    """(b0, b1, b2, a1, a2) of a 2nd-order Butterworth high-pass at f_hz, bilinear with pre-warping."""
    return _biquad("high", f_hz, math.sqrt(2.0), dt)


_INV_Q4 = (2.0 * math.cos(math.pi / 8), 2.0 * math.cos(3 * math.pi / 8))  # 4th-order Butterworth sections


class RingMeter:
    """The cell torque's ringing: a 2nd-order Butterworth high-pass at ``above_hz`` (bilinear, pre-warped; DF2T),
    clipped to +-``clip`` (a torque step's one large transient must not hold the average up for long), squared,
    averaged exponentially over ``window_s``: ``ms`` is the mean square [N^2 m^2]. The first sample sets the
    filter at rest on it (no start-up step). ~10 multiply-adds a tick."""

    __slots__ = ("b0", "b1", "b2", "a1", "a2", "z1", "z2", "k", "ms", "primed", "clip")

    def __init__(self, above_hz: float, window_s: float, dt: float, clip: float = math.inf):
        self.b0, self.b1, self.b2, self.a1, self.a2 = highpass2(above_hz, dt)
        self.clip = clip
        self.k = min(1.0, dt / window_s)
        self.z1 = self.z2 = self.ms = 0.0
        self.primed = False

    def step(self, x: float) -> float:
        if not self.primed:
            self.z2 = self.b2 * x
            self.z1 = self.b1 * x + self.z2
            self.primed = True
        y = self.b0 * x + self.z1
        self.z1 = self.b1 * x - self.a1 * y + self.z2
        self.z2 = self.b2 * x - self.a2 * y
        c = self.clip
        if y > c:
            y = c
        elif y < -c:
            y = -c
        self.ms += self.k * (y * y - self.ms)
        return self.ms


def band4(lo_hz: float, hi_hz: float, dt: float) -> list[tuple[float, float, float, float, float]]:
    """A 4th-order Butterworth high-pass at lo_hz then a 4th-order Butterworth low-pass at hi_hz: 4 sections."""
    return [_biquad("high", lo_hz, iq, dt) for iq in _INV_Q4] + [_biquad("low", hi_hz, iq, dt) for iq in _INV_Q4]


class BandPass:
    """``band4`` as a running filter (DF2T sections). Starts at rest on its first sample: its input is x - x0 (a
    constant torque is no ringing)."""

    __slots__ = ("secs", "z", "primed", "x0")

    def __init__(self, lo_hz: float, hi_hz: float, dt: float):
        self.secs = tuple(band4(lo_hz, hi_hz, dt))
        self.z = [0.0] * (2 * len(self.secs))
        self.primed = False
        self.x0 = 0.0

    def restart(self) -> None:
        self.z = [0.0] * (2 * len(self.secs))
        self.primed = False

    def step(self, x: float) -> float:
        if not self.primed:
            self.x0 = x
            self.primed = True
        y = x - self.x0
        z = self.z
        i = 0
        for b0, b1, b2, a1, a2 in self.secs:
            x_in = y
            y = b0 * x_in + z[i]
            z[i] = b1 * x_in - a1 * y + z[i + 1]
            z[i + 1] = b2 * x_in - a2 * y
            i += 2
        return y


class ResonanceGuard:
    """The trip logic of the fallback (module doc). The band's torque is cut into lobes (half-cycles, between
    crossings of +-amplitude/2, a hysteresis the cell's noise in the band does not reach); the guard trips when
    ``lobes`` lobes in a row each peak at ``amplitude_nm`` or more AND at least ``growth_min`` times the lobe
    before: a ringing that holds or grows. A torque step rings the band filter too, but its lobes die by
    0.27-0.44 per lobe after the second (4th-order Butterworth), so a step of any size makes at most two in a row.
    step(t_meas) -> True on the tick the guard trips; then ``tripped`` stays True and ``beta`` ramps 0 -> 1 over
    the blend (the share of the fallback's path)."""

    __slots__ = ("bp", "amp", "hyst", "lobes", "growth", "sign", "peak", "prev", "count", "tripped", "beta",
                 "dbeta", "trip_amplitude_nm")

    def __init__(self, band_hz: tuple[float, float], amplitude_nm: float, lobes: int, growth_min: float,
                 blend_s: float, dt: float):
        self.bp = BandPass(band_hz[0], band_hz[1], dt)
        self.amp = amplitude_nm
        self.hyst = 0.5 * amplitude_nm
        self.lobes = lobes
        self.growth = growth_min
        self.sign = 0
        self.peak = self.prev = 0.0
        self.count = 0
        self.tripped = False
        self.beta = 0.0
        self.dbeta = 1.0 if blend_s <= 0 else min(1.0, dt / blend_s)
        self.trip_amplitude_nm = math.nan

    def reset(self) -> None:
        """A new run: the filter starts at rest; a tripped guard stays tripped, fully on its fallback."""
        self.bp.restart()
        self.sign = 0
        self.peak = self.prev = 0.0
        self.count = 0
        if self.tripped:
            self.beta = 1.0

    def step(self, t_meas: float) -> bool:
        if self.tripped:
            b = self.beta + self.dbeta
            self.beta = 1.0 if b > 1.0 else b
            return False
        y = self.bp.step(t_meas)
        h = self.hyst
        sg = self.sign
        if sg > 0:
            if y > self.peak:
                self.peak = y
                return False
            if y >= -h:
                return False
        elif sg < 0:
            if -y > self.peak:
                self.peak = -y
                return False
            if y <= h:
                return False
        else:
            if y > h:
                self.sign, self.peak = 1, y
            elif y < -h:
                self.sign, self.peak = -1, -y
            return False
        # the lobe ended: y crossed the other side's hysteresis
        p = self.peak
        if p >= self.amp and p >= self.growth * self.prev:
            self.count += 1
        else:
            self.count = 0
        self.prev = p
        self.sign, self.peak = -sg, abs(y)
        if self.count >= self.lobes:
            self.tripped = True
            self.trip_amplitude_nm = p
            self.beta = self.dbeta
            return True
        return False
