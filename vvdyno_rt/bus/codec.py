"""DBC codec with AUTOSAR E2E Profile 2, built on cantools.

Transmit: one encoder per message, SI units at the API (rad/s, N*m, Pa, normalized U),
every value converted to the DBC unit, made finite (NaN/inf -> the signal's safe value,
counted) and clamped to the signal range before ``Message.encode(..., strict=False)``;
each encoder keeps its own rolling 4-bit counter and writes the Profile 2 CRC.

Receive: one :class:`RxChecker` per known message, dispatched by ID in :meth:`Codec.check`.
It validates DLC, CRC and counter (repeated, lost frames, counter jump, second sender by
interleaved sequences or by arrival rate) and returns SI values, or None; every rejected
frame is counted under exactly one category of :data:`REJECT_CATEGORIES`. No exception
leaves :meth:`Codec.check`, whatever the frame.

:class:`RxState` keeps the newest value of each message (it is the handler given to
:func:`drain`), and assembles the newest complete (speed, torque) pair when a real torque
cell sends the two in separate frames.

Everything is looked up once at construction; the per-frame path does no logging and
builds no dicts of its own (cantools' decode returns one).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import can
import cantools
from cantools.autosar.end_to_end import compute_profile2_crc

from vvdyno_rt.bus import e2e
from vvdyno_rt.bus.config import OWN_MESSAGES, CanConfig, read_control_key
from vvdyno_rt.units import RPM_RAD_S

__all__ = [
    "Codec",
    "RxChecker",
    "RxState",
    "RxStats",
    "RxFrame",
    "CellRx",
    "DynoStatusRx",
    "DynoCommandRx",
    "ControllerStatusRx",
    "ControlRequestRx",
    "ControlAuth",
    "ControlClient",
    "ControlRequestChecker",
    "TxStats",
    "DrainStats",
    "drain",
    "default_dbc_path",
    "load_dbc",
    "REJECT_CATEGORIES",
    "KIND_CELL",
    "KIND_DYNO_STATUS",
    "KIND_DYNO_COMMAND",
    "KIND_CONTROLLER_STATUS",
    "KIND_CONTROL_REQUEST",
    "CONTROLLER_STATES",
    "RPM_TO_RAD_S",
    "RAD_S_TO_RPM",
    "BAR_TO_PA",
]

RPM_TO_RAD_S = RPM_RAD_S  # units.py holds the one definition
RAD_S_TO_RPM = 1.0 / RPM_RAD_S
BAR_TO_PA = 1.0e5
PA_TO_BAR = 1.0e-5

KIND_CELL = "cell"  # speed and/or torque from the (mapped) torque-cell message(s)
KIND_DYNO_STATUS = "DynoStatus"
KIND_DYNO_COMMAND = "DynoCommand"
KIND_CONTROLLER_STATUS = "ControllerStatus"
KIND_CONTROL_REQUEST = "ControlRequest"

#: the CS_State VAL_ table of dbc/vvdyno.dbc
CONTROLLER_STATES = {"WAIT_SENSORS": 0, "READY": 1, "RUNNING": 2, "FAULT": 3, "STOPPING": 4}

REJECT_CATEGORIES = (
    "bad_dlc",
    "bad_crc",
    "repeated_counter",
    "counter_jump",
    "second_sender",
    "unknown_id",
    "error_frame",
    "remote_frame",
    "decode_error",
    "auth_failed",  # ControlRequest: MAC wrong (forged, or no key configured)
    "freshness_failed",  # ControlRequest: freshness not above the last accepted one / outside the window (replay)
)

_REPO_DBC = Path(__file__).resolve().parents[2] / "dbc" / "vvdyno.dbc"
_PKG_DBC = Path(__file__).resolve().parents[1] / "data" / "vvdyno.dbc"


def default_dbc_path() -> Path:
    """``dbc/vvdyno.dbc`` of the source tree, else the copy installed as package data."""
    for p in (_REPO_DBC, _PKG_DBC):
        if p.is_file():
            return p
    raise FileNotFoundError(f"vvdyno.dbc not found (looked at {_REPO_DBC} and {_PKG_DBC})")


def load_dbc(path: str | Path | None = None) -> cantools.database.can.Database:
    """Load a DBC (ours when ``path`` is None) with a clear error naming the file."""
    p = Path(path) if path is not None else default_dbc_path()
    try:
        db = cantools.database.load_file(str(p), database_format="dbc", strict=True)
    except Exception as exc:  # noqa: BLE001 - re-raised with the file name
        raise ValueError(f"cannot load DBC {p}: {exc}") from exc
    return db


# --------------------------------------------------------------------------- results


class CellRx(NamedTuple):
    speed_rad_s: float | None  # None when this frame carries no speed
    torque_nm: float | None  # None when this frame carries no torque
    status: int  # TC_Status bits (0 for a foreign cell)


class DynoStatusRx(NamedTuple):
    dp_pa: float
    swash: float
    fault_bits: int


class DynoCommandRx(NamedTuple):
    u: float
    enable: bool


class ControllerStatusRx(NamedTuple):
    w_v_rad_s: float
    t_veh_hat_nm: float
    state: int
    fault_code: int


class ControlRequestRx(NamedTuple):
    enable: bool
    reset: bool


class RxFrame(NamedTuple):
    kind: str  # one of the KIND_* constants
    values: Any  # CellRx | DynoStatusRx | DynoCommandRx | ControllerStatusRx | ControlRequestRx
    timestamp: float  # the frame's python-can timestamp (interface clock, not monotonic)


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


def _clamp(x: Any, lim: tuple[float, float, float], st: TxStats) -> float:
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


def _e2e_signal_names(message) -> tuple[str, str]:
    """(crc, counter) signal names of a Profile 2 message: byte 0 and byte 1 bits 0..3."""
    crc = ctr = None
    for s in message.signals:
        if s.byte_order == "little_endian" and s.start == 0 and s.length == 8:
            crc = s.name
        elif s.byte_order == "little_endian" and s.start == 8 and s.length == 4:
            ctr = s.name
    if crc is None or ctr is None:
        raise ValueError(
            f"message {message.name}: E2E Profile 2 needs an 8-bit CRC signal in byte 0 and a "
            "4-bit counter in byte 1 bits 0..3 (little-endian); exempt it with can.e2e_exempt"
        )
    return crc, ctr


# --------------------------------------------------------------------------- transmit


class _Tx:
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
            self.counter_name = _e2e_signal_names(message)[1]
        else:  # no E2E: still roll a Profile-2-style counter if the message has one
            try:
                self.counter_name = _e2e_signal_names(message)[1]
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


def _finite(*xs: float) -> bool:
    for x in xs:
        if x != x or x in (math.inf, -math.inf):
            return False
    return True


# --------------------------------------------------------------------------- ControlRequest authentication

#: SecOC data ID of ControlRequest (its CAN ID), the first two bytes of the MAC input
SECOC_DATA_ID = 0x0018
FRESHNESS_BITS = 24  # truncated freshness value on the wire, bytes 2..4
MAC_BYTES = 3  # truncated MAC on the wire, bytes 5..7
_FV_MOD = 1 << FRESHNESS_BITS
_FV_MASK = _FV_MOD - 1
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
        fv = (now & ~_FV_MASK) | wire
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

    def __init__(self, codec: "Codec", key: bytes | None, clock_ms: Callable[[], int] | None = None) -> None:
        self.codec = codec
        self.key = key
        self.clock_ms = clock_ms or _now_ms
        self.freshness = 0
        self._lock = threading.Lock()

    def request(self, enable: bool, reset: bool = False) -> can.Message:
        with self._lock:
            self.freshness = max(self.clock_ms(), self.freshness + 1)
            return self.codec.encode_control_request(enable, reset, key=self.key, freshness=self.freshness)


# --------------------------------------------------------------------------- the codec


class Codec:
    """The message catalogue: encoders (transmit) and checkers (receive).

    ``cfg`` is the ``can:`` section (defaults when None); ``dbc`` overrides ``cfg.dbc``.
    """

    def __init__(self, cfg: CanConfig | None = None, *, dbc: str | Path | None = None) -> None:
        self.cfg = cfg = cfg if cfg is not None else CanConfig()
        self.dbc_path = Path(dbc) if dbc is not None else (Path(cfg.dbc) if cfg.dbc is not None else default_dbc_path())
        self._dbs: dict[Path | None, Any] = {None: load_dbc(self.dbc_path)}
        self.db = self._dbs[None]
        missing = [m for m in OWN_MESSAGES if m not in {x.name for x in self.db.messages}]
        if missing:
            raise ValueError(f"DBC {self.dbc_path} lacks the vvdyno messages {missing}")
        unknown_exempt = set(cfg.e2e_exempt) | set(cfg.data_ids)
        #: name -> cantools Message of our catalogue
        self.messages = {m.name: m for m in self.db.messages}

        # ---- transmit side
        self._tx: dict[tuple[Path | None, str], _Tx] = {}
        for name in OWN_MESSAGES:
            self._tx[(None, name)] = _Tx(self.messages[name], self._data_ids_for(self.messages[name]))
        t = self._tx
        self._tx_tc = t[(None, "TorqueCell")]
        self._tx_dc = t[(None, "DynoCommand")]
        self._tx_cr = t[(None, "ControlRequest")]
        self._tx_ds = t[(None, "DynoStatus")]
        self._tx_cs = t[(None, "ControllerStatus")]

        # ---- torque-cell signal mapping
        sp, tq = cfg.signals.speed, cfg.signals.torque
        sp_dbc, tq_dbc = self._dbc_key(sp.dbc), self._dbc_key(tq.dbc)
        sp_msg, sp_sig = self._resolve(sp_dbc, sp.message, sp.signal, "speed")
        tq_msg, tq_sig = self._resolve(tq_dbc, tq.message, tq.signal, "torque")
        sp_k = sp.sign * (RPM_TO_RAD_S if sp.unit == "rpm" else 1.0)
        tq_k = tq.sign * (1000.0 if tq.unit == "kN_m" else 1.0)
        sp_off, tq_off = sp.offset_rad_s, tq.offset_nm
        self._cell_map = ((sp_msg, sp_sig, sp_k, sp_off, sp_dbc), (tq_msg, tq_sig, tq_k, tq_off, tq_dbc))

        # ---- receive side
        self.stats = RxStats()  # frames not attributable to a message: error, remote, unknown ID
        self.last_error_frame: can.Message | None = None
        self.checkers: dict[str, RxChecker] = {}
        self._rx_by_id: dict[int, RxChecker] = {}
        cell_msgs = [sp_msg] if sp_msg is tq_msg else [sp_msg, tq_msg]
        for m in cell_msgs:
            s_name = sp_sig if m is sp_msg else None
            t_name = tq_sig if m is tq_msg else None
            st_name = "TC_Status" if any(s.name == "TC_Status" for s in m.signals) else None
            self._add_rx(KIND_CELL, m, self._cell_extract(s_name, sp_k, sp_off, t_name, tq_k, tq_off, st_name))
        M = self.messages
        self._add_rx(KIND_DYNO_STATUS, M["DynoStatus"], self._extract_dyno_status)
        self._add_rx(KIND_DYNO_COMMAND, M["DynoCommand"], self._extract_dyno_command)
        self._add_rx(KIND_CONTROLLER_STATUS, M["ControllerStatus"], self._extract_controller_status)
        self._add_control_request_rx(M["ControlRequest"])
        known = set(self.messages) | {m.name for m in cell_msgs}
        stray = sorted(unknown_exempt - known)
        if stray:
            raise ValueError(f"can.e2e_exempt / can.data_ids name unknown messages {stray}; known: {sorted(known)}")

        lim = self._tx_dc.lims
        self._lim_u = lim["DC_U"]
        lim = self._tx_tc.lims
        self._lim_tc_speed, self._lim_tc_torque, self._lim_tc_status = lim["TC_Speed"], lim["TC_Torque"], lim["TC_Status"]
        lim = self._tx_ds.lims
        self._lim_dp, self._lim_swash, self._lim_dfault = lim["DS_DeltaP"], lim["DS_Swash"], lim["DS_FaultBits"]
        lim = self._tx_cs.lims
        self._lim_wv, self._lim_tveh, self._lim_state, self._lim_fault = (
            lim["CS_WVirtual"], lim["CS_TVehHat"], lim["CS_State"], lim["CS_FaultCode"])

    # ---------------------------------------------------------------- construction helpers

    def _data_ids_for(self, message) -> tuple[int, ...] | None:
        cfg = self.cfg
        if not cfg.e2e or message.name in cfg.e2e_exempt:
            return None
        ids = cfg.data_ids.get(message.name)
        if ids is None:
            ids = e2e.data_ids_from_message(message)
        if ids is None:
            raise ValueError(
                f"message {message.name}: E2E is on but no Profile 2 data IDs are known; add "
                f"can.data_ids.{message.name} (16 values) or list it in can.e2e_exempt"
            )
        if message.length < 2:
            raise ValueError(f"message {message.name}: E2E Profile 2 needs at least 2 bytes")
        _e2e_signal_names(message)
        return tuple(ids)

    def _dbc_key(self, dbc: Path | None) -> Path | None:
        """None for the main catalogue (also when named explicitly), else the resolved path."""
        if dbc is None:
            return None
        p = Path(dbc).resolve()
        return None if p == self.dbc_path.resolve() else p

    def _resolve(self, dbc: Path | None, message: str, signal: str, what: str):
        if dbc not in self._dbs:
            self._dbs[dbc] = load_dbc(dbc)
        db = self._dbs[dbc]
        try:
            m = db.get_message_by_name(message)
        except KeyError:
            raise ValueError(f"can.signals.{what}: message {message!r} not in {dbc or self.dbc_path}") from None
        if signal not in {s.name for s in m.signals}:
            raise ValueError(f"can.signals.{what}: signal {signal!r} not in message {message!r} "
                             f"(has {[s.name for s in m.signals]})")
        if m.is_multiplexed() or m.is_container:
            raise ValueError(f"can.signals.{what}: multiplexed/container message {message!r} is not supported")
        return m, signal

    def _add_rx(self, kind: str, message, extract) -> None:
        other = self._rx_by_id.get(message.frame_id)
        if other is not None:
            if other.message is message:
                return
            raise ValueError(f"CAN ID 0x{message.frame_id:X} is used by both {other.name} and {message.name}")
        rx = RxChecker(kind, message, self._data_ids_for(message), extract, self.cfg)
        self.checkers[message.name] = rx
        self._rx_by_id[message.frame_id] = rx

    def _add_control_request_rx(self, message) -> None:
        cfg = self.cfg
        other = self._rx_by_id.get(message.frame_id)
        if other is not None:
            raise ValueError(f"CAN ID 0x{message.frame_id:X} is used by both {other.name} and {message.name}")
        auth = None
        if cfg.control_auth and cfg.control_key_file is not None:
            auth = ControlAuth(read_control_key(cfg.control_key_file), cfg.control_freshness_window_ms)
        rx = ControlRequestChecker(KIND_CONTROL_REQUEST, message, self._data_ids_for(message),
                                   self._extract_control_request, cfg, auth)
        self.checkers[message.name] = rx
        self._rx_by_id[message.frame_id] = rx

    @staticmethod
    def _cell_extract(s_name, sp_k, sp_off, t_name, tq_k, tq_off, st_name):
        def extract(d: dict) -> CellRx | None:
            sp = d[s_name] * sp_k + sp_off if s_name is not None else None
            tq = d[t_name] * tq_k + tq_off if t_name is not None else None
            if (sp is not None and not _finite(sp)) or (tq is not None and not _finite(tq)):
                return None
            return CellRx(sp, tq, d[st_name] if st_name is not None else 0)

        return extract

    @staticmethod
    def _extract_dyno_status(d: dict) -> DynoStatusRx:
        return DynoStatusRx(d["DS_DeltaP"] * BAR_TO_PA, d["DS_Swash"], d["DS_FaultBits"])

    @staticmethod
    def _extract_dyno_command(d: dict) -> DynoCommandRx:
        return DynoCommandRx(d["DC_U"], d["DC_Enable"] == 1)

    @staticmethod
    def _extract_controller_status(d: dict) -> ControllerStatusRx:
        return ControllerStatusRx(d["CS_WVirtual"] * RPM_TO_RAD_S, d["CS_TVehHat"], d["CS_State"], d["CS_FaultCode"])

    @staticmethod
    def _extract_control_request(d: dict) -> ControlRequestRx:
        return ControlRequestRx(d["CR_Enable"] == 1, d["CR_ResetFault"] == 1)

    # ---------------------------------------------------------------- transmit API

    def encode_dyno_command(self, u: float, enable: bool) -> can.Message:
        """DynoCommand: U normalized -1..1 (clamped; NaN/inf -> 0, counted)."""
        tx = self._tx_dc
        v = tx.values
        v["DC_U"] = _clamp(u, self._lim_u, tx.stats)
        v["DC_Enable"] = 1 if enable else 0
        return tx.frame()

    def encode_controller_status(self, w_v_rad_s: float, t_veh_hat_nm: float, state: int | str,
                                 fault_code: int) -> can.Message:
        """ControllerStatus; ``state`` an int 0..4 (or its name, see CONTROLLER_STATES)."""
        tx = self._tx_cs
        v, st = tx.values, tx.stats
        v["CS_WVirtual"] = _clamp(_mul(w_v_rad_s, RAD_S_TO_RPM), self._lim_wv, st)
        v["CS_TVehHat"] = _clamp(t_veh_hat_nm, self._lim_tveh, st)
        if isinstance(state, str):
            s = CONTROLLER_STATES.get(state)
            if s is None:
                st.nonfinite += 1
                s = CONTROLLER_STATES["FAULT"]
            state = s
        v["CS_State"] = int(_clamp(state, self._lim_state, st))
        v["CS_FaultCode"] = int(_clamp(fault_code, self._lim_fault, st))
        return tx.frame()

    def encode_control_request(self, enable: bool, reset: bool, *, key: bytes | None = None,
                               freshness: int = 0) -> can.Message:
        """ControlRequest; with ``key`` authenticated (SecOC-style MAC over the frame and the full 64-bit
        ``freshness``, ms since the epoch, which must increase per frame: see :class:`ControlClient`, which
        keeps it). Without a key the MAC bytes are 0 (refused by a daemon with can.control_auth)."""
        tx = self._tx_cr
        v = tx.values
        v["CR_Enable"] = 1 if enable else 0
        v["CR_ResetFault"] = 1 if reset else 0
        v["CR_Freshness"] = int(freshness) & _FV_MASK
        v["CR_MAC"] = 0
        msg = tx.frame()
        if key is not None:
            data = msg.data
            data[5:5 + MAC_BYTES] = ControlAuth(key).mac(data[1], int(freshness))
            if tx.data_ids is not None:
                data[0] = compute_profile2_crc(data, tx.data_ids[data[1] & 0x0F])
        return msg

    def encode_torque_cell(self, speed_rad_s: float, torque_nm: float, status: int = 0) -> can.Message:
        """Our TorqueCell frame (emulator side), whatever ``can.signals`` maps."""
        tx = self._tx_tc
        v, st = tx.values, tx.stats
        v["TC_Speed"] = _clamp(_mul(speed_rad_s, RAD_S_TO_RPM), self._lim_tc_speed, st)
        v["TC_Torque"] = _clamp(torque_nm, self._lim_tc_torque, st)
        v["TC_Status"] = int(_clamp(status, self._lim_tc_status, st))
        return tx.frame()

    def encode_dyno_status(self, dp_pa: float, swash: float, fault_bits: int) -> can.Message:
        tx = self._tx_ds
        v, st = tx.values, tx.stats
        v["DS_DeltaP"] = _clamp(_mul(dp_pa, PA_TO_BAR), self._lim_dp, st)
        v["DS_Swash"] = _clamp(swash, self._lim_swash, st)
        v["DS_FaultBits"] = int(_clamp(fault_bits, self._lim_dfault, st))
        return tx.frame()

    def encode_cell(self, speed_rad_s: float, torque_nm: float) -> tuple[can.Message, ...]:
        """The frame(s) a cell as mapped by ``can.signals`` sends (emulating a foreign cell):
        one frame when speed and torque share a message, else two (speed first). Other
        signals of a foreign message are sent at their safe value (0 within range)."""
        txs: list[_Tx] = []
        for (m, sig, k, off, dbc), x in zip(self._cell_map, (speed_rad_s, torque_nm)):
            key = (dbc, m.name)
            tx = self._tx.get(key)
            if tx is None:
                tx = self._tx[key] = _Tx(m, self._data_ids_for(m))
            tx.values[sig] = _clamp(_div(_sub(x, off), k), tx.lims[sig], tx.stats)
            if tx not in txs:
                txs.append(tx)
        return tuple(tx.frame() for tx in txs)

    # ---------------------------------------------------------------- receive API

    def check(self, msg: can.Message) -> RxFrame | None:
        """Validate and decode one received frame; None if rejected (and counted)."""
        try:
            if msg.is_error_frame:
                self.stats.error_frame += 1
                self.last_error_frame = msg
                return None
            if msg.is_remote_frame:
                self.stats.remote_frame += 1
                return None
            rx = self._rx_by_id.get(msg.arbitration_id)
            if rx is None or msg.is_extended_id != rx.is_extended:
                self.stats.unknown_id += 1
                return None
            values = rx.check(msg)
            if values is None:
                return None
            return RxFrame(rx.kind, values, msg.timestamp)
        except Exception:  # noqa: BLE001 - nothing may escape the receive path
            self.stats.decode_error += 1
            return None

    @property
    def rx_ids(self) -> tuple[tuple[int, bool], ...]:
        """(arbitration_id, is_extended) of every message a checker exists for (kernel filters)."""
        return tuple((rx.frame_id, rx.is_extended) for rx in self._rx_by_id.values())

    def rx_stats(self) -> RxStats:
        """Totals over all messages plus the unattributable frames (a fresh object)."""
        total = RxStats().add(self.stats)
        for rx in self.checkers.values():
            total.add(rx.stats)
        return total

    def tx_stats(self) -> dict[str, dict[str, int]]:
        return {tx.message.name: tx.stats.as_dict() for tx in self._tx.values()}

    def tx_nonfinite(self) -> int:
        return sum(tx.stats.nonfinite for tx in self._tx.values())

    def reset_rx(self) -> None:
        """Forget counter histories (not the statistics)."""
        for rx in self.checkers.values():
            rx.reset()

    def rx_messages(self) -> list:
        """cantools Messages this codec receives (for bus-load and filters)."""
        return [rx.message for rx in self._rx_by_id.values()]

    def tx_messages(self) -> list:
        return [tx.message for tx in self._tx.values()]


def _mul(x: Any, k: float) -> Any:
    try:
        return x * k
    except Exception:  # noqa: BLE001 - non-numbers are caught by _clamp
        return math.nan


def _sub(x: Any, k: float) -> Any:
    try:
        return x - k
    except Exception:  # noqa: BLE001
        return math.nan


def _div(x: Any, k: float) -> Any:
    try:
        return x / k
    except Exception:  # noqa: BLE001
        return math.nan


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
