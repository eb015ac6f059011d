"""structlog set-up: JSON lines on stderr (journald-friendly). Events only, never per tick."""

from __future__ import annotations

import sys

import structlog

_done = False


def setup(level: str = "info"):
    global _done
    if not _done:
        structlog.configure(
            processors=[
                structlog.processors.add_log_level,
                structlog.processors.TimeStamper(fmt="iso", utc=True),
                structlog.processors.JSONRenderer(sort_keys=True, default=str),
            ],
            logger_factory=structlog.PrintLoggerFactory(file=sys.stderr),
            cache_logger_on_first_use=True,
        )
        _done = True
    return structlog.get_logger("vvdyno-rt")
