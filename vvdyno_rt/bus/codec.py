"""The codec: our catalogue and the can: signal map (a vendor torque cell) at one API.

`Codec` builds one transmit encoder (bus/tx.py) and one receive checker (bus/rx.py) per known message
once, at construction; `Codec.check` dispatches a received frame by ID. No exception leaves it, whatever
the frame.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import can
from cantools.autosar.end_to_end import compute_profile2_crc

from vvdyno_rt.bus import e2e
from vvdyno_rt.bus.config import OWN_MESSAGES, CanConfig, read_control_key
from vvdyno_rt.bus.auth import ControlAuth, MAC_BYTES, FV_MASK
from vvdyno_rt.bus.catalogue import BAR_TO_PA, CONTROLLER_STATES, CellRx, ControlRequestRx, ControllerStatusRx, DynoCommandRx, DynoStatusRx, KIND_CELL, KIND_CONTROLLER_STATUS, KIND_CONTROL_REQUEST, KIND_DYNO_COMMAND, KIND_DYNO_STATUS, RAD_S_TO_RPM, RPM_TO_RAD_S, RxFrame, e2e_signal_names, default_dbc_path, load_dbc
from vvdyno_rt.bus.rx import ControlRequestChecker, RxChecker, RxStats, finite
from vvdyno_rt.bus.tx import MessageEncoder, clamp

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

        # ---- transmit side: one encoder per (DBC, message)
        self._tx: dict[tuple[Path | None, str], MessageEncoder] = {}
        # messages of a device profile that says it has no E2E (can.signals.e2e, can.drive.e2e), beside e2e_exempt
        self._device_exempt: set[str] = set()

        # ---- the drive's profile (can.drive): its command and status frames, ours by default
        dc, ds = cfg.drive.command, cfg.drive.status
        dc_dbc, ds_dbc = self._dbc_key(dc.dbc), self._dbc_key(ds.dbc)
        dc_msg, _ = self._resolve(dc_dbc, dc.message, dc.u_signal, "command.u_signal", "can.drive")
        if dc.enable_signal is not None:
            self._resolve(dc_dbc, dc.message, dc.enable_signal, "command.enable_signal", "can.drive")
        ds_msg, _ = self._resolve(ds_dbc, ds.message, ds.dp_signal, "status.dp_signal", "can.drive")
        for what, sig in (("status.swash_signal", ds.swash_signal), ("status.bits_signal", ds.bits_signal),
                          *((f"status.bits[{i}].signal", b.signal) for i, b in enumerate(ds.bits or ()))):
            if sig is not None:
                self._resolve(ds_dbc, ds.message, sig, what, "can.drive")
        #: the cantools Messages the drive's command and status come in (ours: DynoCommand, DynoStatus)
        self.drive_command_message, self.drive_status_message = dc_msg, ds_msg
        if not cfg.drive.e2e:
            self._device_exempt |= {dc_msg.name, ds_msg.name}
        for name in OWN_MESSAGES:
            self._encoder(None, self.messages[name])
        t = self._tx
        self._tx_tc = t[(None, "TorqueCell")]
        self._tx_cr = t[(None, "ControlRequest")]
        self._tx_cs = t[(None, "ControllerStatus")]
        self._tx_dc = self._encoder(dc_dbc, dc_msg)
        self._tx_ds = self._encoder(ds_dbc, ds_msg)
        self._dc_map = (dc.u_signal, dc.u_sign * dc.u_full_scale, dc.enable_signal, dc.enable_on, dc.enable_off)
        self._ds_bits = (_BitMap((), ds.bits_signal) if ds.bits is None else
                         _bit_map([(i, b, b.signal or ds.bits_signal) for i, b in enumerate(ds.bits)], ds_msg,
                                  "can.drive.status"))
        self._ds_map = (ds.dp_signal, ds.dp_sign * _PA_PER[ds.dp_unit], ds.dp_offset_pa, ds.swash_signal,
                        ds.swash_sign * ds.swash_full_scale, ds.bits_signal)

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
        if not cfg.signals.e2e:
            self._device_exempt |= {m.name for m in cell_msgs}
        #: the cantools Message(s) the torque cell's speed and torque come in (one, or two in separate frames)
        self.cell_messages = tuple(cell_msgs)
        # the cell's status bits (can.signals.status), per cell message: {id(message): _BitMap}
        self._cell_bits = self._cell_status_maps(cfg.signals.status, cell_msgs)
        for m in cell_msgs:
            s_name = sp_sig if m is sp_msg else None
            t_name = tq_sig if m is tq_msg else None
            self._add_rx(KIND_CELL, m, self._cell_extract(s_name, sp_k, sp_off, t_name, tq_k, tq_off,
                                                          self._cell_bits.get(id(m))))
        M = self.messages
        self._add_rx(KIND_DYNO_STATUS, ds_msg, self._dyno_status_extract())
        self._dc_extract = self._dyno_command_extract()
        self._add_rx(KIND_DYNO_COMMAND, dc_msg, self._dc_extract)
        self._add_rx(KIND_CONTROLLER_STATUS, M["ControllerStatus"], self._extract_controller_status)
        self._add_control_request_rx(M["ControlRequest"])
        known = set(self.messages) | {m.name for m in cell_msgs} | {dc_msg.name, ds_msg.name}
        stray = sorted(unknown_exempt - known)
        if stray:
            raise ValueError(f"can.e2e_exempt / can.data_ids name unknown messages {stray}; known: {sorted(known)}")

        self._lim_u = self._tx_dc.lims[dc.u_signal]
        lim = self._tx_tc.lims
        self._lim_tc_speed, self._lim_tc_torque, self._lim_tc_status = lim["TC_Speed"], lim["TC_Torque"], lim["TC_Status"]
        lim = self._tx_cs.lims
        self._lim_wv, self._lim_tveh, self._lim_state, self._lim_fault = (
            lim["CS_WVirtual"], lim["CS_TVehHat"], lim["CS_State"], lim["CS_FaultCode"])

    # ---------------------------------------------------------------- construction helpers

    def _data_ids_for(self, message) -> tuple[int, ...] | None:
        cfg = self.cfg
        if not cfg.e2e or message.name in cfg.e2e_exempt or message.name in self._device_exempt:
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
        e2e_signal_names(message)
        return tuple(ids)

    def _dbc_key(self, dbc: Path | None) -> Path | None:
        """None for the main catalogue (also when named explicitly), else the resolved path."""
        if dbc is None:
            return None
        p = Path(dbc).resolve()
        return None if p == self.dbc_path.resolve() else p

    def _resolve(self, dbc: Path | None, message: str, signal: str | None, what: str, section: str = "can.signals"):
        if dbc not in self._dbs:
            self._dbs[dbc] = load_dbc(dbc)
        db = self._dbs[dbc]
        try:
            m = db.get_message_by_name(message)
        except KeyError:
            raise ValueError(f"{section}.{what}: message {message!r} not in {dbc or self.dbc_path}") from None
        if signal is not None and signal not in {s.name for s in m.signals}:
            raise ValueError(f"{section}.{what}: signal {signal!r} not in message {message!r} "
                             f"(has {[s.name for s in m.signals]})")
        if m.is_multiplexed() or m.is_container:
            raise ValueError(f"{section}.{what}: multiplexed/container message {message!r} is not supported")
        return m, signal

    @staticmethod
    def _cell_status_maps(cst, cell_msgs) -> dict[int, "_BitMap"]:
        def home(sig: str, what: str):
            for m in cell_msgs:
                if any(x.name == sig for x in m.signals):
                    return m
            raise ValueError(f"can.signals.status.{what}: signal {sig!r} is in none of the cell's messages "
                             f"({ {m.name: [x.name for x in m.signals] for m in cell_msgs} })")

        if cst.bits is None:
            if cst.signal is None:
                m = next((m for m in cell_msgs if any(x.name == "TC_Status" for x in m.signals)), None)
                return {} if m is None else {id(m): _BitMap((), "TC_Status")}
            return {id(home(cst.signal, "signal")): _BitMap((), cst.signal)}
        per: dict[int, tuple[Any, list]] = {}
        for i, b in enumerate(cst.bits):
            name = b.signal or cst.signal
            m = home(name, f"bits[{i}].signal")
            per.setdefault(id(m), (m, []))[1].append((i, b, name))
        return {k: _bit_map(entries, m, "can.signals.status") for k, (m, entries) in per.items()}

    def _encoder(self, dbc: Path | None, message) -> MessageEncoder:
        key = (dbc, message.name)
        tx = self._tx.get(key)
        if tx is None:
            tx = self._tx[key] = MessageEncoder(message, self._data_ids_for(message))
        return tx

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
    def _cell_extract(s_name, sp_k, sp_off, t_name, tq_k, tq_off, bits):
        decode = bits.decode if bits is not None else None

        def extract(d: dict) -> CellRx | None:
            sp = d[s_name] * sp_k + sp_off if s_name is not None else None
            tq = d[t_name] * tq_k + tq_off if t_name is not None else None
            if (sp is not None and not finite(sp)) or (tq is not None and not finite(tq)):
                return None
            return CellRx(sp, tq, decode(d) if decode is not None else 0)

        return extract

    def _dyno_status_extract(self):
        dp_sig, dp_k, dp_off, sw_sig, sw_k, _ = self._ds_map
        decode = self._ds_bits.decode

        def extract(d: dict) -> DynoStatusRx | None:
            dp = d[dp_sig] * dp_k + dp_off
            sw = d[sw_sig] / sw_k if sw_sig is not None else 0.0
            if not finite(dp, sw):
                return None
            return DynoStatusRx(dp, sw, decode(d))

        return extract

    def _dyno_command_extract(self):
        u_sig, u_k, en_sig, en_on, _ = self._dc_map

        def extract(d: dict) -> DynoCommandRx | None:
            u = d[u_sig] / u_k
            if not finite(u):
                return None
            return DynoCommandRx(u, d[en_sig] == en_on if en_sig is not None else True)

        return extract

    @staticmethod
    def _extract_controller_status(d: dict) -> ControllerStatusRx:
        return ControllerStatusRx(d["CS_WVirtual"] * RPM_TO_RAD_S, d["CS_TVehHat"], d["CS_State"], d["CS_FaultCode"])

    @staticmethod
    def _extract_control_request(d: dict) -> ControlRequestRx:
        return ControlRequestRx(d["CR_Enable"] == 1, d["CR_ResetFault"] == 1)

    # ---------------------------------------------------------------- transmit API

    def encode_dyno_command(self, u: float, enable: bool) -> can.Message:
        """The drive's command (DynoCommand, or the profile's message): U normalized -1..1 in the DBC's unit
        (clamped to the signal's range; NaN/inf -> 0, counted) and the enable."""
        tx = self._tx_dc
        v = tx.values
        u_sig, u_k, en_sig, en_on, en_off = self._dc_map
        v[u_sig] = clamp(_mul(u, u_k), self._lim_u, tx.stats)
        if en_sig is not None:
            v[en_sig] = en_on if enable else en_off
        return tx.frame()

    def encode_controller_status(self, w_v_rad_s: float, t_veh_hat_nm: float, state: int | str,
                                 fault_code: int) -> can.Message:
        """ControllerStatus; ``state`` an int 0..4 (or its name, see CONTROLLER_STATES)."""
        tx = self._tx_cs
        v, st = tx.values, tx.stats
        v["CS_WVirtual"] = clamp(_mul(w_v_rad_s, RAD_S_TO_RPM), self._lim_wv, st)
        v["CS_TVehHat"] = clamp(t_veh_hat_nm, self._lim_tveh, st)
        if isinstance(state, str):
            s = CONTROLLER_STATES.get(state)
            if s is None:
                st.nonfinite += 1
                s = CONTROLLER_STATES["FAULT"]
            state = s
        v["CS_State"] = int(clamp(state, self._lim_state, st))
        v["CS_FaultCode"] = int(clamp(fault_code, self._lim_fault, st))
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
        v["CR_Freshness"] = int(freshness) & FV_MASK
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
        v["TC_Speed"] = clamp(_mul(speed_rad_s, RAD_S_TO_RPM), self._lim_tc_speed, st)
        v["TC_Torque"] = clamp(torque_nm, self._lim_tc_torque, st)
        v["TC_Status"] = int(clamp(status, self._lim_tc_status, st))
        return tx.frame()

    def encode_dyno_status(self, dp_pa: float, swash: float, fault_bits: int) -> can.Message:
        """The drive's status (emulator side; DynoStatus, or the profile's message): ΔP, the displacement, and
        `fault_bits` in our DS_FaultBits layout written by meaning into the profile's bits."""
        tx = self._tx_ds
        v, st, lims = tx.values, tx.stats, tx.lims
        dp_sig, dp_k, dp_off, sw_sig, sw_k, _ = self._ds_map
        v[dp_sig] = clamp(_div(_sub(dp_pa, dp_off), dp_k), lims[dp_sig], st)
        if sw_sig is not None:
            v[sw_sig] = clamp(_mul(swash, sw_k), lims[sw_sig], st)
        self._ds_bits.encode(v, fault_bits, lims, st)
        return tx.frame()

    def encode_cell(self, speed_rad_s: float, torque_nm: float, status: int = 0) -> tuple[can.Message, ...]:
        """The frame(s) a cell as mapped by ``can.signals`` sends (emulating a foreign cell):
        one frame when speed and torque share a message, else two (speed first); `status` in our TC_Status
        layout, written by meaning into the profile's status bits. Other signals of a foreign message are sent
        at their safe value (0 within range)."""
        txs: list[MessageEncoder] = []
        for (m, sig, k, off, dbc), x in zip(self._cell_map, (speed_rad_s, torque_nm)):
            tx = self._encoder(dbc, m)
            tx.values[sig] = clamp(_div(_sub(x, off), k), tx.lims[sig], tx.stats)
            if tx not in txs:
                txs.append(tx)
        for tx in txs:
            bm = self._cell_bits.get(id(tx.message))
            if bm is not None:
                bm.encode(tx.values, status, tx.lims, tx.stats)
        return tuple(tx.frame() for tx in txs)

    # ---------------------------------------------------------------- receive API

    def decode_dyno_command(self, msg: can.Message) -> DynoCommandRx | None:
        """The drive command in `msg` as U and enable (the profile's scaling), without the receive checks (E2E,
        counter, rate): for tools looking at a recording; None when it does not decode."""
        try:
            return self._dc_extract(self.drive_command_message.decode(msg.data, decode_choices=False))
        except Exception:  # noqa: BLE001 - garbage
            return None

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

    def status_bits(self) -> dict[str, list[str]]:
        """The device status bits the supervisor acts on, by device ("cell", "drive"): "message.signal bit n:
        meaning" per bit (an empty cell list: the cell reports none that is checked)."""
        from vvdyno_rt.flags import CELL_STATUS_BITS, DYNO_FAULT_BITS

        cell = [f"{m.name}.{line}" for m in self.cell_messages if id(m) in self._cell_bits
                for line in self._cell_bits[id(m)].describe(CELL_STATUS_BITS)]
        drive = [f"{self.drive_status_message.name}.{line}" for line in self._ds_bits.describe(DYNO_FAULT_BITS)]
        return {"cell": cell, "drive": drive}

    def rx_messages(self) -> list:
        """cantools Messages this codec receives (for bus-load and filters)."""
        return [rx.message for rx in self._rx_by_id.values()]

    def tx_messages(self) -> list:
        return [tx.message for tx in self._tx.values()]


def _mul(x: Any, k: float) -> Any:
    try:
        return x * k
    except Exception:  # noqa: BLE001 - non-numbers are caught by clamp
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


_PA_PER = {"bar": BAR_TO_PA, "Pa": 1.0, "kPa": 1e3, "MPa": 1e6, "psi": 6894.757293168361}


_OUR_BITS_LIM = (0.0, 255.0, 0.0)  # our 8-bit layouts (lo, hi, safe), as tx._signal_limits gives them


class _BitMap:
    """A device's status bits <-> ours, by meaning. `entries`: (signal, bit or None, our mask, active_low); with
    `identity` (no bits configured) the status signal already is in our layout."""

    __slots__ = ("entries", "identity")

    def __init__(self, entries, identity: str | None) -> None:
        self.entries, self.identity = tuple(entries), identity

    def describe(self, ours: dict[int, str]) -> list[str]:
        """What is checked, a line per bit: "signal bit n: meaning" (`ours`: our layout's bit -> meaning)."""
        if self.identity is not None:
            return [f"{self.identity} bit {b.bit_length() - 1}: {n}" for b, n in ours.items()]
        return [f"{sig}{f' bit {bit}' if bit is not None else ''}{' = 0' if low else ''}: {ours[mask]}"
                for sig, bit, mask, low in self.entries]

    def decode(self, d: dict) -> int:
        if self.identity is not None:
            return int(d[self.identity])
        out = 0
        for sig, bit, mask, low in self.entries:
            v = int(d[sig])
            on = ((v >> bit) & 1) == 1 if bit is not None else v != 0
            if on != low:
                out |= mask
        return out

    def encode(self, values: dict, ours: Any, lims: dict, stats) -> None:  # noqa: ANN001
        """`ours` (our layout; anything not a number in range is counted and taken as 0) into `values`."""
        if self.identity is not None:
            values[self.identity] = int(clamp(ours, lims[self.identity], stats))
            return
        ours = int(clamp(ours, _OUR_BITS_LIM, stats))
        for sig in {e[0] for e in self.entries if e[1] is not None}:
            values[sig] = 0
        for sig, bit, mask, low in self.entries:
            on = bool(ours & mask) != low
            if bit is None:
                values[sig] = 1 if on else 0
            elif on:
                values[sig] = int(values[sig]) | (1 << bit)


def _bit_map(entries, message, where: str) -> _BitMap:
    """The _BitMap of a profile's status bits on `message`: `entries` (index, StatusBit, its signal's name), each
    bit checked against its signal's length and its meaning mapped to our bit."""
    from vvdyno_rt.bus.config import CELL_MEANINGS, DRIVE_MEANINGS

    meanings = CELL_MEANINGS if where.startswith("can.signals") else DRIVE_MEANINGS
    sigs = {s.name: s for s in message.signals}
    out = []
    for i, b, name in entries:
        sig = sigs[name]
        if b.bit is not None and b.bit >= sig.length:
            raise ValueError(f"{where}.bits[{i}].bit: {b.bit} is beyond signal {name!r} ({sig.length} bits)")
        out.append((name, b.bit, 1 << meanings.index(b.means), b.active_low))
    return _BitMap(out, None)
