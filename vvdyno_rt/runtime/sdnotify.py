"""systemd notify protocol without dependencies (Type=notify, WatchdogSec=).

A datagram to ``$NOTIFY_SOCKET`` (an AF_UNIX path, or the abstract namespace when it starts with
``@``). The socket is opened once, non-blocking and close-on-exec: a notify call never blocks the RT
loop (if systemd's queue is full the message is dropped and counted). When NOTIFY_SOCKET is unset
(not under systemd, or tests) every call is a cheap no-op returning False.

    n = SdNotifier()           # reads the environment once
    n.ready(); n.status("RUNNING")
    iv = n.watchdog_interval_s()   # WatchdogSec, or None; ping at least every iv/2, only while healthy
    n.watchdog()               # from the loop
    n.stopping()
"""

from __future__ import annotations

import errno
import os
import socket

__all__ = [
    "SdNotifier",
    "parse_notify_address",
    "watchdog_interval_s",
]

_READY = b"READY=1"
_WATCHDOG = b"WATCHDOG=1"
_STOPPING = b"STOPPING=1"
_RELOADING = b"RELOADING=1"


def parse_notify_address(value: str | None) -> str | bytes | None:
    """``/run/systemd/notify`` -> that path; ``@name`` -> b"\\0name" (abstract); else None."""
    if not value:
        return None
    if value.startswith("@"):
        return b"\0" + value[1:].encode()
    if value.startswith("/"):
        return value
    return None  # e.g. vsock: addresses (systemd >= 254) are not supported here


def watchdog_interval_s(environ=None, pid: int | None = None) -> float | None:
    """WatchdogSec from WATCHDOG_USEC, or None when no watchdog is configured for this process
    (unset, not a positive integer, or WATCHDOG_PID names another process)."""
    env = os.environ if environ is None else environ
    usec = env.get("WATCHDOG_USEC")
    if not usec:
        return None
    wpid = env.get("WATCHDOG_PID")
    if wpid:
        try:
            if int(wpid) != (os.getpid() if pid is None else pid):
                return None
        except ValueError:
            return None
    try:
        v = int(usec)
    except ValueError:
        return None
    return v / 1e6 if v > 0 else None


class SdNotifier:
    """One notify socket for the process. Methods return True when the datagram was sent."""

    def __init__(self, environ=None, *, unset_environment: bool = False):
        env = os.environ if environ is None else environ
        self.address = parse_notify_address(env.get("NOTIFY_SOCKET"))
        self._watchdog_s = watchdog_interval_s(env)
        self.sent = 0
        self.errors = 0
        self.last_error: str | None = None
        self._sock: socket.socket | None = None
        if self.address is not None:
            try:
                self._sock = socket.socket(
                    socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_NONBLOCK | socket.SOCK_CLOEXEC
                )
            except OSError as ex:
                self._record(ex)
        if unset_environment and environ is None:  # children (the logger) must not talk to systemd
            for k in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID"):
                os.environ.pop(k, None)

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    def _record(self, ex: OSError) -> None:
        self.errors += 1
        self.last_error = f"{errno.errorcode.get(ex.errno or 0, ex.errno)}: {ex.strerror}"

    def notify(self, message: str | bytes) -> bool:
        """Send one raw notify datagram (e.g. ``"READY=1\\nSTATUS=..."``)."""
        sock = self._sock
        if sock is None:
            return False
        if isinstance(message, str):
            message = message.encode()
        try:
            sock.sendto(message, self.address)
        except OSError as ex:  # EAGAIN (queue full), ECONNREFUSED/ENOENT (systemd gone): drop, count
            self._record(ex)
            return False
        self.sent += 1
        return True

    def ready(self, status: str | None = None) -> bool:
        return self.notify(_READY if status is None else _READY + b"\nSTATUS=" + status.encode())

    def watchdog(self) -> bool:
        return self.notify(_WATCHDOG)

    def status(self, text: str) -> bool:
        return self.notify(b"STATUS=" + text.replace("\n", " ").encode())

    def stopping(self) -> bool:
        return self.notify(_STOPPING)

    def reloading(self) -> bool:
        return self.notify(_RELOADING)

    def watchdog_interval_s(self) -> float | None:
        """WatchdogSec (not the ping period: ping at least every half of it)."""
        return self._watchdog_s

    def close(self) -> None:
        sock, self._sock = self._sock, None
        if sock is not None:
            sock.close()

    def __enter__(self) -> SdNotifier:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
