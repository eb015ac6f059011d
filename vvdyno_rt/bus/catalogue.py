"""The message catalogue: loading the DBC (ours, dbc/vvdyno.dbc, or a vendor's), the kinds of message the
daemon knows, the receive rejection categories and the decoded results' types."""

from __future__ import annotations

from pathlib import Path
from typing import Any, NamedTuple

import cantools

from vvdyno_rt.flags import State
from vvdyno_rt.units import RPM_RAD_S


RPM_TO_RAD_S = RPM_RAD_S  # units.py holds the one definition
RAD_S_TO_RPM = 1.0 / RPM_RAD_S
BAR_TO_PA = 1.0e5
PA_TO_BAR = 1.0e-5

KIND_CELL = "cell"  # speed and/or torque from the (mapped) torque-cell message(s)
KIND_DYNO_STATUS = "DynoStatus"
KIND_DYNO_COMMAND = "DynoCommand"
KIND_CONTROLLER_STATUS = "ControllerStatus"
KIND_CONTROL_REQUEST = "ControlRequest"

#: the CS_State VAL_ table of dbc/vvdyno.dbc: the supervisor's states, defined once in flags.State
CONTROLLER_STATES = {s.name: int(s) for s in State}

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


def e2e_signal_names(message) -> tuple[str, str]:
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
