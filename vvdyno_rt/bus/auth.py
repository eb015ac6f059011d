"""ControlRequest authentication, SecOC-style: a truncated freshness value and a truncated AES-CMAC over
the request (the key from can.control_key_file), checked before a request can enable the dyno or reset a
fault; ControlClient is the sending side."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import can
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # annotations only: the codec builds these
    from vvdyno_rt.bus.codec import Codec


# --------------------------------------------------------------------------- ControlRequest authentication

#: SecOC data ID of ControlRequest (its CAN ID), the first two bytes of the MAC input
SECOC_DATA_ID = 0x0018
FRESHNESS_BITS = 24  # truncated freshness value on the wire, bytes 2..4
MAC_BYTES = 3  # truncated MAC on the wire, bytes 5..7
_FV_MOD = 1 << FRESHNESS_BITS
FV_MASK = _FV_MOD - 1
_FV_HALF = _FV_MOD >> 1


def _now_ms() -> int:
    return time.time_ns() // 1_000_000


class ControlAuth:
    """AUTOSAR SecOC-style authentication of ControlRequest (see the DBC comment of ControlRequest).

    MAC = AES-128-CMAC(key, data ID (2 bytes) || byte 1 || full freshness value (8 bytes)), truncated to its
    first 3 bytes (frame bytes 5..7). Freshness value = milliseconds since the Unix epoch (sender's clock), on the
    wire its low 24 bits (bytes 2..4); the receiver rebuilds the full value nearest its own clock, and accepts it
    only strictly above the last accepted one and within ``window_ms`` of its clock. ``clock_ms`` is injectable
    (tests); ``last`` is the last accepted full freshness value."""

    __slots__ = ("_algo", "window_ms", "clock_ms", "last")

    def __init__(self, key: bytes, window_ms: float = 1000.0, clock_ms: Callable[[], int] | None = None) -> None:
        from cryptography.hazmat.primitives.ciphers import algorithms

        if len(key) != 16:
            raise ValueError(f"ControlRequest key: AES-128 needs 16 bytes, got {len(key)}")
        self._algo = algorithms.AES(bytes(key))
        self.window_ms = float(window_ms)
        self.clock_ms = clock_ms or _now_ms
        self.last = 0

    def mac(self, byte1: int, freshness: int) -> bytes:
        from cryptography.hazmat.primitives.cmac import CMAC

        c = CMAC(self._algo)
        c.update(SECOC_DATA_ID.to_bytes(2, "big") + bytes((byte1 & 0xFF,)) + (freshness & (2**64 - 1)).to_bytes(8, "big"))
        return c.finalize()[:MAC_BYTES]

    def verify(self, data: bytes | bytearray) -> str | None:
        """None when the frame is authentic and fresh (``last`` advances), else the refusal category
        ("auth_failed" / "freshness_failed")."""
        from cryptography.hazmat.primitives.constant_time import bytes_eq

        now = self.clock_ms()
        wire = data[2] | (data[3] << 8) | (data[4] << 16)
        fv = (now & ~FV_MASK) | wire
        if fv - now > _FV_HALF:
            fv -= _FV_MOD
        elif now - fv > _FV_HALF:
            fv += _FV_MOD
        if fv < 0 or not bytes_eq(self.mac(data[1], fv), bytes(data[5:5 + MAC_BYTES])):
            return "auth_failed"
        if fv <= self.last or abs(fv - now) > self.window_ms:
            return "freshness_failed"
        self.last = fv
        return None


class ControlClient:
    """The automation system's side: authenticated ControlRequest frames with a strictly increasing freshness
    value (``max(now_ms, last + 1)``). Thread-safe (a refresher thread and a reset may share one client).

    ``key`` None sends unauthenticated frames (MAC 0), which a daemon with ``can.control_auth`` refuses."""

    def __init__(self, codec: Codec, key: bytes | None, clock_ms: Callable[[], int] | None = None) -> None:
        self.codec = codec
        self.key = key
        self.clock_ms = clock_ms or _now_ms
        self.freshness = 0
        self._lock = threading.Lock()

    def request(self, enable: bool, reset: bool = False) -> can.Message:
        with self._lock:
            self.freshness = max(self.clock_ms(), self.freshness + 1)
            return self.codec.encode_control_request(enable, reset, key=self.key, freshness=self.freshness)
