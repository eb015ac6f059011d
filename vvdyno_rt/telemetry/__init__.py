"""Telemetry path: shared-memory SPSC rings (RT process -> logger process) and the logger process.

``LoggerProcess`` / ``run_logger`` are loaded on first access so that
``python -m vvdyno_rt.telemetry.logger`` does not import its own module twice.
"""

from vvdyno_rt.telemetry.ring import FLAG_ERROR, FLAG_EXTENDED, FLAG_REMOTE, FLAG_RX, EventRing, FrameRing, RingError, SampleRing

__all__ = [
    "FLAG_ERROR",
    "FLAG_EXTENDED",
    "FLAG_REMOTE",
    "FLAG_RX",
    "EventRing",
    "FrameRing",
    "LoggerProcess",
    "RingError",
    "SampleRing",
    "run_logger",
]


def __getattr__(name: str):
    if name in ("LoggerProcess", "run_logger"):
        from vvdyno_rt.telemetry import logger

        return getattr(logger, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
