"""Transmit: one encoder per message, SI units at the API (rad/s, N*m, Pa, normalized U), every value
converted to the DBC unit, made finite (NaN/inf -> the signal's safe value, counted) and clamped to the
signal range before ``Message.encode(..., strict=False)``; each encoder keeps its own rolling 4-bit counter
and writes the AUTOSAR E2E Profile 2 CRC."""

from __future__ import annotations

import math
from typing import Any

import can
from cantools.autosar.end_to_end import compute_profile2_crc

from vvdyno_rt.bus.catalogue import e2e_signal_names

class TxStats:
    __slots__ = ("frames", "nonfinite", "clamped")

    def __init__(self) -> None:
        self.frames = self.nonfinite = self.clamped = 0

    def as_dict(self) -> dict[str, int]:
        return {"frames": self.frames, "nonfinite": self.nonfinite, "clamped": self.clamped}


# --------------------------------------------------------------------------- helpers


def _signal_limits(sig) -> tuple[float, float, float]:
    """(lo, hi, safe) in physical (DBC) units: the DBC range intersected with what the
    raw bits can hold; ``safe`` is 0 moved into the range."""
    scale = sig.scale or 1.0
    offset = sig.offset or 0.0
    if sig.is_float:
        big = 3.4e38 if sig.length == 32 else 1.7e308
        raw_lo, raw_hi = -big, big
    elif sig.is_signed:
        raw_lo, raw_hi = -(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1
    else:
        raw_lo, raw_hi = 0, (1 << sig.length) - 1
    a, b = raw_lo * scale + offset, raw_hi * scale + offset
    lo, hi = min(a, b), max(a, b)
    mn, mx = sig.minimum, sig.maximum
    if not (mn == 0 and mx == 0):  # [0|0] means "no range" in many DBCs
        if mn is not None and mn > lo:
            lo = float(mn)
        if mx is not None and mx < hi:
            hi = float(mx)
    if lo > hi:  # inconsistent DBC range: fall back to what the bits hold
        lo, hi = min(a, b), max(a, b)
    safe = min(max(0.0, lo), hi)
    return float(lo), float(hi), float(safe)


def clamp(x: Any, lim: tuple[float, float, float], st: TxStats) -> float:
    """Finite and within range; NaN/inf/non-numbers -> safe value (counted)."""
    try:
        x = float(x)
    except (TypeError, ValueError, OverflowError):
        st.nonfinite += 1
        return lim[2]
    if x != x or x in (math.inf, -math.inf):
        st.nonfinite += 1
        return lim[2]
    if x < lim[0]:
        st.clamped += 1
        return lim[0]
    if x > lim[1]:
        st.clamped += 1
        return lim[1]
    return x


# --------------------------------------------------------------------------- transmit


class MessageEncoder:
    """Encoder state of one message: a reused signal dict, limits, counter, data IDs."""

    __slots__ = ("message", "encode", "values", "lims", "counter", "counter_name", "data_ids",
                 "frame_id", "is_extended", "length", "stats")

    def __init__(self, message, data_ids: tuple[int, ...] | None) -> None:
        self.message = message
        self.encode = message.encode
        self.lims = {s.name: _signal_limits(s) for s in message.signals}
        self.values: dict[str, Any] = {s.name: self.lims[s.name][2] for s in message.signals}
        for s in message.signals:
            if not s.is_float and s.scale == 1 and s.offset == 0:
                self.values[s.name] = int(self.values[s.name])
        self.counter = 0
        self.data_ids = data_ids
        if data_ids is not None:
            self.counter_name = e2e_signal_names(message)[1]
        else:  # no E2E: still roll a Profile-2-style counter if the message has one
            try:
                self.counter_name = e2e_signal_names(message)[1]
            except ValueError:
                self.counter_name = None
        self.frame_id = message.frame_id
        self.is_extended = message.is_extended_frame
        self.length = message.length
        self.stats = TxStats()

    def frame(self) -> can.Message:
        values = self.values
        ids = self.data_ids
        c = self.counter
        if self.counter_name is not None:
            values[self.counter_name] = c
            self.counter = (c + 1) & 0x0F
        payload = bytearray(self.encode(values, True, False, False))
        if ids is not None:
            payload[0] = compute_profile2_crc(payload, ids[c])
        self.stats.frames += 1
        return can.Message(arbitration_id=self.frame_id, is_extended_id=self.is_extended,
                           dlc=self.length, data=payload, check=False)
