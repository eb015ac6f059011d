"""Receive: one RxChecker per known message validates DLC, CRC and counter (repeated, lost frames, counter
jump, second sender by interleaved sequences or by arrival rate) and returns SI values, or None; every
rejected frame is counted under exactly one category of REJECT_CATEGORIES (bus/catalogue.py).

RxState keeps the newest value of each message (it is the handler given to drain), and assembles the
newest complete (speed, torque) pair when a real torque cell sends the two in separate frames. The
per-frame path does no logging and builds no dicts of its own (cantools' decode returns one).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import can
from cantools.autosar.end_to_end import compute_profile2_crc

from vvdyno_rt.bus.config import CanConfig
from vvdyno_rt.bus.auth import ControlAuth
from vvdyno_rt.bus.catalogue import CellRx, ControlRequestRx, ControllerStatusRx, DynoCommandRx, DynoStatusRx, KIND_CELL, KIND_CONTROLLER_STATUS, KIND_CONTROL_REQUEST, KIND_DYNO_COMMAND, KIND_DYNO_STATUS, REJECT_CATEGORIES
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # annotations only: the codec builds these
    from vvdyno_rt.bus.codec import Codec

# --------------------------------------------------------------------------- statistics


class RxStats:
    """Receive counters. ``rejected`` is the sum of the REJECT_CATEGORIES."""

    #: cell_* (torque-cell messages only, counted by :class:`RxState`): frames the E2E check accepted but that
    #: are not used as a measurement -- status bits set, a step no shaft can make, the first frame after a gap
    __slots__ = REJECT_CATEGORIES + ("accepted", "lost_frames", "counter_gaps",
                                     "cell_status_bad", "cell_step_bad", "cell_gap_dropped")

    def __init__(self) -> None:
        for name in self.__slots__:
            setattr(self, name, 0)

    @property
    def rejected(self) -> int:
        return sum(getattr(self, c) for c in REJECT_CATEGORIES)

    def as_dict(self) -> dict[str, int]:
        d = {name: getattr(self, name) for name in self.__slots__}
        d["rejected"] = self.rejected
        return d

    def add(self, other: "RxStats") -> "RxStats":
        for name in self.__slots__:
            setattr(self, name, getattr(self, name) + getattr(other, name))
        return self

    def __repr__(self) -> str:
        return f"RxStats({', '.join(f'{k}={v}' for k, v in self.as_dict().items() if v)})"


# --------------------------------------------------------------------------- receive


class RxChecker:
    """Receive-side checks and decoding of one message (one arbitration ID)."""

    __slots__ = ("kind", "name", "message", "frame_id", "is_extended", "length", "decode",
                 "data_ids", "extract", "stats", "max_gap", "_h1", "_h2", "_h3", "_last", "last_gap",
                 "_win_len", "_win_limit", "_win_t0", "_win_n")

    def __init__(self, kind: str, message, data_ids: tuple[int, ...] | None,
                 extract: Callable[[dict], Any], cfg: CanConfig) -> None:
        self.kind = kind
        self.name = message.name
        self.message = message
        self.frame_id = message.frame_id
        self.is_extended = message.is_extended_frame
        self.length = message.length
        self.decode = message.decode_simple
        self.data_ids = data_ids
        self.extract = extract
        self.stats = RxStats()
        self.max_gap = 1 + cfg.max_lost_frames
        cycle_ms = message.cycle_time
        if cfg.rate_check_factor is not None and cycle_ms:
            periods = cfg.rate_window_periods
            self._win_len = periods * cycle_ms * 1e-3
            self._win_limit = math.ceil(cfg.rate_check_factor * (periods + 1))
        else:
            self._win_len = 0.0
            self._win_limit = 0
        self.reset()

    def reset(self) -> None:
        """Forget the counter history and the rate window (e.g. after a long silence)."""
        self._h1 = self._h2 = self._h3 = -1
        self._last = None  # the payload of the frame that set _h1 (a reference, not a copy)
        self.last_gap = 0  # frames lost just before the last accepted frame (0: it continued the sequence)
        self._win_t0 = -math.inf
        self._win_n = 0

    def check(self, msg: can.Message):
        """Decoded SI values (a NamedTuple) or None; the caller has matched the ID."""
        st = self.stats
        data = msg.data
        n = self.length
        if msg.dlc != n or data is None or len(data) != n or msg.is_fd:
            st.bad_dlc += 1
            return None
        ids = self.data_ids
        if ids is not None:
            c = data[1] & 0x0F
            if compute_profile2_crc(data, ids[c]) != data[0]:
                st.bad_crc += 1
                return None
            h1 = self._h1
            self.last_gap = 0
            if h1 >= 0:
                d = (c - h1) & 0x0F
                if d == 0:
                    # the same frame again is a repetition; the same counter with other contents is a second
                    # sender (e.g. a forger sending the next counter just before the genuine frame)
                    if data == self._last:
                        st.repeated_counter += 1
                    else:
                        st.second_sender += 1
                    return None
                self._last = data
                h2 = self._h2
                h3 = self._h3
                self._h3 = h2
                self._h2 = h1
                self._h1 = c
                if d != 1:
                    # c continues an older sequence than the newest one: two interleaved senders
                    if (h2 >= 0 and c == ((h2 + 1) & 0x0F)) or (h3 >= 0 and c == ((h3 + 1) & 0x0F)):
                        st.second_sender += 1
                        return None
                    if d > self.max_gap:
                        st.counter_jump += 1
                        return None
                    st.lost_frames += d - 1
                    st.counter_gaps += 1
                    self.last_gap = d - 1
            else:
                self._h1 = c
                self._last = data
        if self._win_limit:
            ts = msg.timestamp
            if ts > 0.0:
                if ts - self._win_t0 > self._win_len or ts < self._win_t0:
                    self._win_t0 = ts
                    self._win_n = 1
                else:
                    self._win_n += 1
                    if self._win_n > self._win_limit:
                        st.second_sender += 1
                        return None
        try:
            values = self.extract(self.decode(data, False, True))
        except Exception:  # noqa: BLE001 - counted; nothing may escape
            values = None
        if values is None:
            st.decode_error += 1
            return None
        st.accepted += 1
        return values


class ControlRequestChecker(RxChecker):
    """RxChecker of ControlRequest: after E2E and decoding, the SecOC-style authentication (only here, on the
    rare ControlRequest frame, never per tick). A refused frame is moved from ``accepted`` to ``auth_failed`` or
    ``freshness_failed``; ``refused`` counts them and ``refused_reason`` tells the last one."""

    __slots__ = ("auth", "required", "refused", "refused_reason")

    def __init__(self, kind: str, message, data_ids, extract, cfg: CanConfig, auth: ControlAuth | None) -> None:
        super().__init__(kind, message, data_ids, extract, cfg)
        self.auth = auth
        self.required = cfg.control_auth
        self.refused = 0
        self.refused_reason = ""

    def check(self, msg: can.Message):
        values = RxChecker.check(self, msg)
        if values is None or not self.required:
            return values
        auth = self.auth
        if auth is None:
            why, reason = "auth_failed", "no control key configured (can.control_key_file)"
        else:
            why = auth.verify(msg.data)
            if why is None:
                return values
            reason = "MAC wrong (forged or wrong key)" if why == "auth_failed" else "freshness not above the last accepted / outside the window (replay)"
        st = self.stats
        st.accepted -= 1
        setattr(st, why, getattr(st, why) + 1)
        self.refused += 1
        self.refused_reason = reason
        return None


def finite(*xs: float) -> bool:
    for x in xs:
        if x != x or x in (math.inf, -math.inf):
            return False
    return True


# --------------------------------------------------------------------------- receive state


class RxState:
    """Newest value of each message; an instance is the handler for :func:`drain`.

    ``*_seq`` counters increase by one per accepted frame (``cell_seq`` per complete pair):
    the supervisor measures staleness by when they last changed, on its own clock.

    Torque-cell plausibility: a cell frame the E2E check accepted is still not used as a measurement (the
    previous sample stays, as for a missing frame) when its TC_Status has any bit set (speed invalid, torque
    invalid, overload; reserved), when it is the first frame after a counter gap (a frame whose counter jumped
    ahead is as likely a replayed old frame as a genuine one after lost frames: the sequence must continue
    before values are used again), or -- with ``cell_limits`` -- when speed or torque moved further from the
    last used sample than a shaft can in the time between them (``cell_limits`` = (rad/s per s, N*m per s,
    speed margin rad/s, torque margin N*m, nominal period s); the time is the frame spacing, at least the
    nominal period per cell frame seen since). Each is counted here (``cell_status_bad`` with the bits in
    ``cell_status_bits``, ``cell_step_bad``, ``cell_gap_dropped``) and in the checker's :class:`RxStats`;
    :meth:`cell_sequence_errors` sums the cell frames the counter check rejected (repeated, jump, second
    sender / counter conflict). The supervisor faults on them past a limit.
    """

    __slots__ = ("check", "cell", "cell_status", "cell_seq", "cell_timestamp", "_sp", "_tq",
                 "cell_status_bad", "cell_status_bits", "cell_step_bad", "cell_gap_dropped", "_by_id",
                 "_cell_checkers", "_lim", "_dw", "_dtq", "_mw", "_mtq", "_period", "_ref_w", "_ref_t",
                 "_ref_ts", "_since",
                 "_cell_taken", "dyno_status", "dyno_status_seq", "dyno_command", "dyno_command_seq",
                 "controller_status", "controller_status_seq", "control_request", "control_request_seq",
                 "reset_requested", "_cr_checker")

    def __init__(self, codec: Codec,
                 cell_limits: tuple[float, float, float, float, float] | None = None) -> None:
        self.check = codec.check
        self.cell: tuple[float, float] | None = None  # newest complete (speed_rad_s, torque_nm)
        self.cell_status = 0
        self.cell_status_bad = self.cell_status_bits = self.cell_step_bad = self.cell_gap_dropped = 0
        self._by_id = codec._rx_by_id
        self._cell_checkers = tuple(c for c in codec.checkers.values() if c.kind is KIND_CELL)
        self._lim = cell_limits is not None
        self._dw, self._dtq, self._mw, self._mtq, self._period = (
            cell_limits if cell_limits is not None else (math.inf, math.inf, 0.0, 0.0, 1e-3))
        self._ref_w = self._ref_t = math.nan  # the last sample used (nan: none yet)
        self._ref_ts = 0.0
        self._since = 0  # torque-carrying cell frames since that sample
        self.cell_seq = 0
        self.cell_timestamp = 0.0
        self._sp: float | None = None
        self._tq: float | None = None
        self._cell_taken = 0
        self.dyno_status: DynoStatusRx | None = None
        self.dyno_status_seq = 0
        self.dyno_command: DynoCommandRx | None = None
        self.dyno_command_seq = 0
        self.controller_status: ControllerStatusRx | None = None
        self.controller_status_seq = 0
        self.control_request: ControlRequestRx | None = None
        self.control_request_seq = 0
        self.reset_requested = False  # latched until take_reset()
        self._cr_checker = codec.checkers.get("ControlRequest")

    @property
    def control_refused(self) -> tuple[int, str]:
        """(ControlRequests refused by authentication / freshness so far, the last reason)."""
        c = self._cr_checker
        return (c.refused, c.refused_reason) if isinstance(c, ControlRequestChecker) else (0, "")

    def __call__(self, msg: can.Message) -> None:
        f = self.check(msg)
        if f is None:
            return
        kind, v = f.kind, f.values
        if kind is KIND_CELL:
            self._cell(msg, v, f.timestamp)
        elif kind is KIND_DYNO_STATUS:
            self.dyno_status = v
            self.dyno_status_seq += 1
        elif kind is KIND_DYNO_COMMAND:
            self.dyno_command = v
            self.dyno_command_seq += 1
        elif kind is KIND_CONTROLLER_STATUS:
            self.controller_status = v
            self.controller_status_seq += 1
        elif kind is KIND_CONTROL_REQUEST:
            self.control_request = v
            self.control_request_seq += 1
            if v.reset:
                self.reset_requested = True

    def _cell(self, msg: can.Message, v: CellRx, ts: float) -> None:
        if v.torque_nm is not None:
            self._since += 1
        chk = self._by_id.get(msg.arbitration_id)
        if v.status:
            self.cell_status_bad += 1
            self.cell_status_bits = v.status
            if chk is not None:
                chk.stats.cell_status_bad += 1
            return
        if chk is not None and chk.last_gap:
            self.cell_gap_dropped += 1
            chk.stats.cell_gap_dropped += 1
            return
        if v.speed_rad_s is not None:
            self._sp = v.speed_rad_s
        if v.torque_nm is not None:
            self._tq = v.torque_nm
        sp, tq = self._sp, self._tq
        if sp is None or tq is None:
            return
        self._sp = self._tq = None
        if self._lim and self._ref_w == self._ref_w:
            el = self._since * self._period
            rts = self._ref_ts
            if ts > 0.0 and rts > 0.0 and ts - rts > el:
                el = ts - rts
            if abs(sp - self._ref_w) > self._dw * el + self._mw or abs(tq - self._ref_t) > self._dtq * el + self._mtq:
                self.cell_step_bad += 1
                if chk is not None:
                    chk.stats.cell_step_bad += 1
                return
        self._ref_w, self._ref_t, self._ref_ts, self._since = sp, tq, ts, 0
        self.cell = (sp, tq)
        self.cell_status = v.status
        self.cell_seq += 1
        self.cell_timestamp = ts

    def cell_sequence_errors(self) -> int:
        """Cell frames the counter check rejected: repeated counter, counter jump, second sender / conflict."""
        n = 0
        for c in self._cell_checkers:
            st = c.stats
            n += st.repeated_counter + st.counter_jump + st.second_sender
        return n

    def take_cell(self) -> tuple[float, float] | None:
        """The newest complete pair if it is new since the last call, else None."""
        if self.cell_seq == self._cell_taken:
            return None
        self._cell_taken = self.cell_seq
        return self.cell

    def take_reset(self) -> bool:
        r = self.reset_requested
        self.reset_requested = False
        return r


# --------------------------------------------------------------------------- drain


class DrainStats:
    __slots__ = ("frames", "superseded", "drains", "truncated", "empty_polls")

    def __init__(self) -> None:
        self.frames = self.superseded = self.drains = self.truncated = self.empty_polls = 0

    def as_dict(self) -> dict[str, int]:
        return {k: getattr(self, k) for k in self.__slots__}


def _software_filtered(bus) -> bool:
    return bool(getattr(bus, "filters", None)) and not getattr(bus, "_is_filtered", False)


def drain(bus: can.BusABC, handler: Callable[[can.Message], Any], max_frames: int = 64, *,
          stats: DrainStats | None = None, extra_polls: int | None = None) -> int:
    """Empty the RX queue without blocking: ``recv(timeout=0)`` until it is empty or
    ``max_frames`` frames were handled. Returns the number of frames handled.

    Every frame goes to ``handler`` (the counter check must see all of them); frames
    beyond the newest of each arbitration ID are counted as ``superseded``. With software
    filtering (python-can filters on an interface that cannot filter in the kernel, e.g.
    ``virtual``) ``recv(0)`` returns None when it drops a filtered frame even though more
    are queued: then up to ``extra_polls`` (default 4) consecutive Nones are tolerated.
    Exceptions of ``bus.recv`` (interface down, remote server gone) propagate.
    """
    if extra_polls is None:
        extra_polls = 4 if _software_filtered(bus) else 0
    recv = bus.recv
    seen: set[int] = set()
    n = 0
    empties = 0  # consecutive
    nones = 0  # total
    superseded = 0
    try:
        while n < max_frames:
            msg = recv(0)
            if msg is None:
                nones += 1
                if empties >= extra_polls:
                    break
                empties += 1
                continue
            empties = 0
            n += 1
            if not msg.is_error_frame:
                aid = msg.arbitration_id
                if aid in seen:
                    superseded += 1
                else:
                    seen.add(aid)
            handler(msg)
    finally:
        if stats is not None:
            stats.drains += 1
            stats.frames += n
            stats.superseded += superseded
            stats.empty_polls += nones
            if n >= max_frames:
                stats.truncated += 1
    return n
