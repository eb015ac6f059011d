"""The runtime: the one tick (tick.py), the supervisor, the daemon with its bus I/O and lifecycle, and the
real-time primitives under them (deadline clock, RT setup, systemd notify, child processes). One line per module:
docs/layout.md; the loop: docs/loop.md.

``clock`` and ``sdnotify`` are imported eagerly (light, stdlib only); ``rtsetup`` on first access
(it is also run as ``python -m vvdyno_rt.runtime.rtsetup`` by ``probe()``).
"""

from vvdyno_rt.runtime.clock import HAVE_CLOCK_NANOSLEEP, PeriodicSchedule, monotonic_ns, sleep_until_ns
from vvdyno_rt.runtime.sdnotify import SdNotifier

__all__ = ["HAVE_CLOCK_NANOSLEEP", "PeriodicSchedule", "SdNotifier", "monotonic_ns", "rtsetup", "sleep_until_ns"]


def __getattr__(name: str):
    if name == "rtsetup":
        import importlib

        return importlib.import_module(".rtsetup", __name__)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
