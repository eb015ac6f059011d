"""Bus load from the DBC cycle times and the bitrate.

Classic CAN frame length in bits, including the 3-bit intermission, for ``n`` data bytes
(Davis, Burns, Bril, Lukkien, "CAN schedulability analysis: refuted, revisited and
revised", Real-Time Systems 35, 2007):

* nominal (no stuff bits):   ``g + 8n + 13``
* worst case with stuffing:  ``g + 8n + 13 + floor((g + 8n - 1) / 4)``

with ``g = 34`` for 11-bit (base) and ``g = 54`` for 29-bit (extended) identifiers; the
13 bits are CRC delimiter, ACK slot and delimiter, end of frame and intermission, which
are not stuffed. An 8-byte base frame is 111 bits nominal and 135 worst case.

Event-driven messages (no cycle time) contribute nothing to the periodic load and are
listed with ``cycle_time_ms=None``. CAN FD frames are not modelled (our catalogue is classic).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path

__all__ = ["frame_bits", "MessageLoad", "BusLoad", "bus_load", "bus_load_from_dbc", "bus_load_for_config"]


def frame_bits(n_bytes: int, extended: bool = False) -> tuple[int, int]:
    """(nominal, worst-case) bits on the wire of a classic data frame, incl. intermission."""
    if not 0 <= n_bytes <= 8:
        raise ValueError(f"classic CAN carries 0..8 data bytes, not {n_bytes}")
    g = 54 if extended else 34
    nominal = g + 8 * n_bytes + 13
    worst = nominal + (g + 8 * n_bytes - 1) // 4
    return nominal, worst


@dataclass(frozen=True)
class MessageLoad:
    name: str
    frame_id: int
    extended: bool
    length: int
    cycle_time_ms: float | None
    bits_nominal: int
    bits_worst: int
    load_nominal: float  # fraction of the bitrate, 0..1
    load_worst: float


@dataclass(frozen=True)
class BusLoad:
    bitrate: int
    messages: tuple[MessageLoad, ...]
    total_nominal: float
    total_worst: float
    warn_fraction: float = 0.5
    warning: bool = field(default=False)

    def as_dict(self) -> dict:
        return asdict(self)

    def summary(self) -> str:
        lines = [f"bus load at {self.bitrate / 1000:g} kbit/s: {100 * self.total_nominal:.1f} % nominal, "
                 f"{100 * self.total_worst:.1f} % worst case"
                 + (f"  WARNING: above {100 * self.warn_fraction:.0f} %" if self.warning else "")]
        for m in self.messages:
            cyc = f"{m.cycle_time_ms:g} ms" if m.cycle_time_ms else "event"
            lines.append(f"  0x{m.frame_id:03X} {m.name:<20} {cyc:>8}  {m.bits_nominal}-{m.bits_worst} bit  "
                         f"{100 * m.load_nominal:5.2f}-{100 * m.load_worst:5.2f} %")
        return "\n".join(lines)


def bus_load(messages: Iterable, bitrate: int, *, warn_fraction: float = 0.5,
             cycle_time_overrides_ms: Mapping[str, float] | None = None) -> BusLoad:
    """Load of cantools Messages (their ``cycle_time`` in ms, i.e. GenMsgCycleTime).
    ``warning`` is set when the worst-case total exceeds ``warn_fraction``."""
    if bitrate <= 0:
        raise ValueError("bitrate must be positive")
    overrides = dict(cycle_time_overrides_ms or {})
    rows = []
    seen = set()
    for m in messages:
        key = (m.frame_id, m.is_extended_frame)
        if key in seen:
            continue
        seen.add(key)
        length = min(m.length, 8)
        nom, worst = frame_bits(length, m.is_extended_frame)
        cyc = overrides.get(m.name, m.cycle_time)
        cyc = float(cyc) if cyc else None
        if cyc:
            per_s = 1000.0 / cyc
            ln, lw = nom * per_s / bitrate, worst * per_s / bitrate
        else:
            ln = lw = 0.0
        rows.append(MessageLoad(m.name, m.frame_id, m.is_extended_frame, length, cyc, nom, worst, ln, lw))
    rows.sort(key=lambda r: (r.extended, r.frame_id))
    tn = sum(r.load_nominal for r in rows)
    tw = sum(r.load_worst for r in rows)
    return BusLoad(bitrate, tuple(rows), tn, tw, warn_fraction, tw > warn_fraction)


def bus_load_from_dbc(path: str | Path | None, bitrate: int, **kwargs) -> BusLoad:
    """Load of every message in a DBC (ours when ``path`` is None)."""
    from vvdyno_rt.bus.catalogue import load_dbc

    return bus_load(load_dbc(path).messages, bitrate, **kwargs)


def bus_load_for_config(cfg=None) -> BusLoad:
    """Load of what a configured system puts on the bus: our catalogue plus the mapped
    torque-cell message(s) (instead of our TorqueCell when a foreign cell is mapped)."""
    from vvdyno_rt.bus.codec import Codec

    codec = Codec(cfg)
    # what is on the bus: the controller's own status, the automation's requests, and the device profiles' frames
    # (the drive's command and status, the cell's message(s)) -- ours, or a vendor's instead
    msgs = [codec.messages["ControllerStatus"], codec.messages["ControlRequest"], codec.drive_command_message,
            codec.drive_status_message, *codec.cell_messages]
    return bus_load(list({id(m): m for m in msgs}.values()), codec.cfg.bitrate,
                    warn_fraction=codec.cfg.busload_warn_fraction)
