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
from vvdyno_rt.bus.catalogue import BAR_TO_PA, CONTROLLER_STATES, CellRx, ControlRequestRx, ControllerStatusRx, DynoCommandRx, DynoStatusRx, KIND_CELL, KIND_CONTROLLER_STATUS, KIND_CONTROL_REQUEST, KIND_DYNO_COMMAND, KIND_DYNO_STATUS, PA_TO_BAR, RAD_S_TO_RPM, RPM_TO_RAD_S, RxFrame, e2e_signal_names, default_dbc_path, load_dbc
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

        # ---- transmit side
        self._tx: dict[tuple[Path | None, str], MessageEncoder] = {}
        for name in OWN_MESSAGES:
            self._tx[(None, name)] = MessageEncoder(self.messages[name], self._data_ids_for(self.messages[name]))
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
        #: the cantools Message(s) the torque cell's speed and torque come in (one, or two in separate frames)
        self.cell_messages = tuple(cell_msgs)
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
        e2e_signal_names(message)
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
            if (sp is not None and not finite(sp)) or (tq is not None and not finite(tq)):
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
        v["DC_U"] = clamp(u, self._lim_u, tx.stats)
        v["DC_Enable"] = 1 if enable else 0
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
        tx = self._tx_ds
        v, st = tx.values, tx.stats
        v["DS_DeltaP"] = clamp(_mul(dp_pa, PA_TO_BAR), self._lim_dp, st)
        v["DS_Swash"] = clamp(swash, self._lim_swash, st)
        v["DS_FaultBits"] = int(clamp(fault_bits, self._lim_dfault, st))
        return tx.frame()

    def encode_cell(self, speed_rad_s: float, torque_nm: float) -> tuple[can.Message, ...]:
        """The frame(s) a cell as mapped by ``can.signals`` sends (emulating a foreign cell):
        one frame when speed and torque share a message, else two (speed first). Other
        signals of a foreign message are sent at their safe value (0 within range)."""
        txs: list[MessageEncoder] = []
        for (m, sig, k, off, dbc), x in zip(self._cell_map, (speed_rad_s, torque_nm)):
            key = (dbc, m.name)
            tx = self._tx.get(key)
            if tx is None:
                tx = self._tx[key] = MessageEncoder(m, self._data_ids_for(m))
            tx.values[sig] = clamp(_div(_sub(x, off), k), tx.lims[sig], tx.stats)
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
