"""Bus creation from the ``can:`` config section.

* ``socketcan``: kernel ``can_filters`` for the IDs we receive, error frames on (or off),
  optional larger socket receive buffer.
* ``virtual``: python-can's in-process bus (no filters, so a None from ``recv(0)`` means
  the queue is empty).
* ``remote``: a python-can-remote client, ``ws://127.0.0.1:PORT/`` (see :mod:`.hub`).
* any other python-can interface (pcan, kvaser, ...) with bitrate and filters.

python-can configuration files (~/.canrc, $CAN_INTERFACE...) are ignored: the YAML is the
only source of truth.
"""

from __future__ import annotations

import logging
import socket
from collections.abc import Iterable

import can

from vvdyno_rt.bus.config import CanConfig

__all__ = ["open_bus", "close_bus", "BusOpenError", "can_filters_for"]

log = logging.getLogger(__name__)


class BusOpenError(RuntimeError):
    """The CAN bus could not be opened; the message names interface and channel."""


def can_filters_for(ids: Iterable[tuple[int, bool]]) -> list[dict]:
    """python-can filter list matching exactly the given (arbitration_id, is_extended)."""
    out = []
    for aid, ext in sorted(set(ids)):
        out.append({"can_id": aid, "can_mask": 0x1FFFFFFF if ext else 0x7FF, "extended": ext})
    return out


def _rx_ids_from_config(cfg: CanConfig) -> tuple[tuple[int, bool], ...]:
    from vvdyno_rt.bus.codec import Codec  # local: the codec loads DBCs

    return Codec(cfg).rx_ids


def open_bus(can_cfg: CanConfig | None = None, *, interface: str | None = None, channel: str | None = None,
             receive_own_messages: bool | None = None,
             rx_ids: Iterable[tuple[int, bool]] | None = None) -> can.BusABC:
    """Open the bus of ``can_cfg`` (keywords override its fields).

    ``rx_ids`` -- (arbitration_id, is_extended) for the kernel filters (socketcan and
    hardware interfaces); default: every message a :class:`~.codec.Codec` of this config
    receives (``Codec.rx_ids``).
    """
    cfg = can_cfg if can_cfg is not None else CanConfig()
    iface = interface or cfg.interface
    chan = channel if channel is not None else cfg.channel
    own = cfg.receive_own_messages if receive_own_messages is None else receive_own_messages
    try:
        if iface == "virtual":
            bus = can.Bus(interface="virtual", channel=chan, receive_own_messages=own, ignore_config=True)
        elif iface == "remote":
            url = chan if "://" in chan else "ws://" + chan
            # the keywords travel to the server and configure this client's virtual bus there
            bus = can.Bus(interface="remote", channel=url, receive_own_messages=own, ignore_config=True)
            _remote_errors_as_can_errors(bus, url)
        else:
            kwargs: dict = {"receive_own_messages": own}
            if cfg.kernel_filters:
                ids = tuple(rx_ids) if rx_ids is not None else _rx_ids_from_config(cfg)
                kwargs["can_filters"] = can_filters_for(ids)
            if iface == "socketcan":
                kwargs["ignore_rx_error_frames"] = not cfg.error_frames
                kwargs["fd"] = False
            else:
                kwargs["bitrate"] = cfg.bitrate
            bus = can.Bus(interface=iface, channel=chan, ignore_config=True, **kwargs)
    except BusOpenError:
        raise
    except Exception as exc:  # noqa: BLE001 - re-raised with interface and channel
        raise BusOpenError(f"cannot open CAN bus interface={iface!r} channel={chan!r}: "
                           f"{type(exc).__name__}: {exc}") from exc
    if iface == "socketcan" and cfg.rx_buffer_bytes:
        sock = getattr(bus, "socket", None)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, cfg.rx_buffer_bytes)
            got = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
            log.info("can rx buffer: asked %d bytes, kernel gives %d", cfg.rx_buffer_bytes, got)
        except (AttributeError, OSError) as exc:
            log.warning("could not set SO_RCVBUF=%d on %s: %s", cfg.rx_buffer_bytes, chan, exc)
    return bus


def _remote_errors_as_can_errors(bus: can.BusABC, url: str) -> None:
    """python-can-remote raises ``WebsocketClosed`` (a bare Exception) from ``recv`` once the
    server is gone; re-raise it as ``can.CanOperationError`` like any interface going down."""
    try:
        from can_remote.websocket import WebsocketClosed
    except ImportError:  # pragma: no cover
        return
    recv = bus.recv

    def recv_checked(timeout: float | None = None):
        try:
            return recv(timeout)
        except WebsocketClosed as exc:
            raise can.CanOperationError(f"remote CAN server {url} closed the connection: {exc}") from exc

    bus.recv = recv_checked  # type: ignore[method-assign]


def close_bus(bus: can.BusABC | None) -> None:
    """Shut a bus down, never raising (a remote client whose server is gone raises in
    ``shutdown``)."""
    if bus is None:
        return
    try:
        bus.shutdown()
    except Exception as exc:  # noqa: BLE001
        log.debug("bus shutdown: %s", exc)
        # keep BusABC.__del__ from retrying (and printing "Exception ignored ...")
        try:
            bus._is_shutdown = True
        except Exception:  # noqa: BLE001
            pass
