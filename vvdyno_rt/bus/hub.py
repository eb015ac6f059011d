"""A two-process CAN bus on a machine without kernel CAN: a python-can-remote server.

The server (``can_remote.server.RemoteServer``, MIT) holds one in-process python-can
``virtual`` bus; every websocket client gets its own virtual bus instance on it, so a
frame a client sends reaches all *other* clients and, unless that client asked for
``receive_own_messages=True``, not itself. Clients connect with
``can.Bus(interface="remote", channel=url)`` (``factory.open_bus`` with interface "remote").

We run the server with our own tiny entry point (``python -m vvdyno_rt.bus.hub``) rather
than ``python -m can_remote -i virtual -c NAME -H 127.0.0.1 -p PORT`` because: it binds
port 0 and reports the port it got (no free-port race), it only logs warnings (the
can_remote CLI forces DEBUG logging), and it exits when its parent process dies (no
orphaned servers after a crashed test). Only loopback addresses are accepted.

Behaviour worth knowing (python-can-remote 0.3.0, checked by the tests):

* after the server goes away, the client's ``recv`` raises
  ``can_remote.websocket.WebsocketClosed`` (an ``Exception``, not a ``can.CanError``);
  the first ``send`` after that still "succeeds" (the frame is lost), later ones raise
  ``BrokenPipeError``; ``shutdown`` raises ``OSError`` (use ``factory.close_bus``).
* a client that disconnects only loses its own virtual bus; the others keep going.
* frames sent before a receiving client connected are not delivered to it.
"""

from __future__ import annotations


if __name__ == "__main__":  # a process of its own: keep python-can from importing asammdf (~1 s, threads)
    import sys as _sys

    _sys.modules.setdefault("asammdf", None)

import argparse
import contextlib
import os
import select
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path

__all__ = ["CanHub", "HubError", "can_hub"]

_LOOPBACK = ("127.0.0.1", "localhost", "::1")
_PORT_TAG = "VVDYNO_HUB_PORT"


class HubError(RuntimeError):
    pass


class CanHub:
    """Start/stop a python-can-remote server on loopback; ``url`` is the client channel.

    >>> with CanHub("demo") as url:           # doctest: +SKIP
    ...     bus = can.Bus(interface="remote", channel=url)
    """

    def __init__(self, channel: str = "vvdyno", *, host: str = "127.0.0.1", port: int = 0,
                 startup_timeout_s: float = 15.0, log_path: str | Path | None = None, rt_priority: int = 0) -> None:
        if host not in _LOOPBACK:
            raise ValueError(f"CanHub only serves on loopback (127.0.0.1), not {host!r}")
        self.channel = channel
        self.host = host
        self.port = port
        self.startup_timeout_s = startup_timeout_s
        self.log_path = Path(log_path) if log_path is not None else None
        self.rt_priority = rt_priority
        self._proc: subprocess.Popen | None = None
        self._log = None

    @property
    def url(self) -> str:
        if self._proc is None:
            raise HubError("hub not started")
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}/"

    @property
    def pid(self) -> int | None:
        return self._proc.pid if self._proc is not None else None

    def running(self) -> bool:
        return self._proc is not None and self._proc.poll() is None

    def start(self) -> str:
        if self._proc is not None:
            return self.url
        if self.log_path is not None:
            self._log = open(self.log_path, "w+b")  # noqa: SIM115 - closed in stop()
        else:
            self._log = tempfile.TemporaryFile()  # noqa: SIM115
        from vvdyno_rt.runtime.procs import child_env

        env = child_env()
        cmd = [sys.executable, "-m", "vvdyno_rt.bus.hub", "--channel", self.channel, "--host", self.host,
               "--port", str(self.port), "--parent-pid", str(os.getpid()), "--rt-priority", str(self.rt_priority)]
        self._proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=self._log, stdin=subprocess.DEVNULL,
                                      env=env)
        try:
            self.port = self._read_port()
            self._wait_accepting()
        except BaseException:
            self.stop()
            raise
        return self.url

    def _read_port(self) -> int:
        deadline = time.monotonic() + self.startup_timeout_s
        out = self._proc.stdout
        buf = b""
        while time.monotonic() < deadline:
            r, _, _ = select.select([out], [], [], 0.1)
            if r:
                chunk = os.read(out.fileno(), 4096)
                if not chunk:
                    break
                buf += chunk
                if b"\n" in buf:
                    line = buf.split(b"\n", 1)[0].decode(errors="replace").strip()
                    tag, _, port = line.partition(" ")
                    if tag == _PORT_TAG and port.isdigit():
                        out.close()
                        return int(port)
                    break
            if self._proc.poll() is not None:
                break
        raise HubError(f"python-can-remote server did not start on {self.host}: {self._log_tail()}")

    def _wait_accepting(self) -> None:
        deadline = time.monotonic() + self.startup_timeout_s
        while True:
            try:
                with socket.create_connection((self.host, self.port), timeout=0.5):
                    return
            except OSError as exc:
                if self._proc.poll() is not None or time.monotonic() > deadline:
                    raise HubError(f"hub on {self.host}:{self.port} does not accept: {exc}; {self._log_tail()}") from exc
                time.sleep(0.02)

    def _log_tail(self, n: int = 2000) -> str:
        if self._log is None:
            return ""
        try:
            self._log.flush()
            self._log.seek(0)
            return self._log.read().decode(errors="replace")[-n:]
        except (OSError, ValueError):
            return ""

    def stop(self, timeout_s: float = 5.0) -> None:
        proc, self._proc = self._proc, None
        if proc is not None:
            if proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(timeout_s)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait(timeout_s)
            if proc.stdout is not None and not proc.stdout.closed:
                proc.stdout.close()
        if self._log is not None:
            self._log.close()
            self._log = None

    def __enter__(self) -> str:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def __del__(self) -> None:  # last resort; stop() is the API
        with contextlib.suppress(Exception):
            self.stop(timeout_s=1.0)


@contextlib.contextmanager
def can_hub(channel: str = "vvdyno", **kwargs) -> Iterator[str]:
    """Context manager yielding the ``ws://127.0.0.1:PORT/`` channel URL."""
    hub = CanHub(channel, **kwargs)
    try:
        yield hub.start()
    finally:
        hub.stop()


# --------------------------------------------------------------------------- server process


def _serve(channel: str, host: str, port: int, parent_pid: int | None, rt_priority: int = 0) -> int:
    import logging

    # The relay runs several Python threads per client at ~2 kHz of frames: with the default 5 ms GIL
    # switch interval a frame can wait 5-15 ms behind another thread (measured). Switch fast, and take
    # SCHED_FIFO (best effort) before any thread exists, so every handler thread inherits it.
    sys.setswitchinterval(0.0001)
    if rt_priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(rt_priority))
        except (OSError, AttributeError):
            pass

    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    from can_remote.server import RemoteServer

    if host not in _LOOPBACK:
        print(f"refusing to serve on non-loopback host {host!r}", file=sys.stderr)
        return 2
    server = RemoteServer(host, port, interface="virtual", channel=channel)
    print(f"{_PORT_TAG} {server.server_port}", flush=True)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.2}, daemon=True).start()
    while not stop.wait(0.5):
        if parent_pid is not None and os.getppid() != parent_pid:
            break  # parent died: we were re-parented
    server.shutdown()
    server.server_close()
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m vvdyno_rt.bus.hub",
                                 description="python-can-remote server with a virtual bus, loopback only")
    ap.add_argument("--channel", default="vvdyno")
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=0, help="0 = any free port (printed as 'VVDYNO_HUB_PORT n')")
    ap.add_argument("--parent-pid", type=int, default=None, help="exit when this process is no longer the parent")
    ap.add_argument("--rt-priority", type=int, default=0, help="SCHED_FIFO priority for the relay (best effort); 0 = none")
    a = ap.parse_args(argv)
    return _serve(a.channel, a.host, a.port, a.parent_pid, a.rt_priority)


if __name__ == "__main__":
    sys.exit(main())
