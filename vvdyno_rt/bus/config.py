"""The ``can:`` section of the daemon / emulator configuration (pydantic v2).

Every field carries its unit in the name where it has one. Defaults give a working
in-process setup (python-can ``virtual``) on our own catalogue ``dbc/vvdyno.dbc`` with
AUTOSAR E2E Profile 2 on every message.

A real torque cell that sends speed and torque in its own frames is described by
``signals``: each measured quantity is mapped to a (message, signal) of a DBC -- the
cell maker's DBC can be used as is -- with a sign, an offset and the physical unit the
DBC uses. The SI value the controller sees is::

    value_si = sign * value_dbc * unit_to_si + offset_si
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Literal

import can
from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, field_validator, model_validator
from pydantic_core import PydanticCustomError

__all__ = ["CanConfig", "SpeedSignalMap", "TorqueSignalMap", "CellSignals"]

#: message names of our own catalogue (dbc/vvdyno.dbc)
OWN_MESSAGES = ("TorqueCell", "DynoCommand", "ControlRequest", "DynoStatus", "ControllerStatus")


def _not_bool(v: Any) -> Any:
    if isinstance(v, bool):
        raise PydanticCustomError("strict_number", "expected a number, not a bool")
    return v


Sign = Annotated[Literal[1, -1], BeforeValidator(_not_bool)]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class SpeedSignalMap(_Model):
    """Where the shaft speed comes from."""

    dbc: Path | None = Field(None, description="DBC holding the message; None = the main catalogue (can.dbc)")
    message: str = "TorqueCell"
    signal: str = "TC_Speed"
    unit: Literal["rpm", "rad_s"] = Field("rpm", description="physical unit of the DBC signal")
    sign: Sign = 1
    offset_rad_s: float = Field(0.0, strict=True, allow_inf_nan=False, ge=-1e4, le=1e4,
                                description="added after sign and unit conversion")


class TorqueSignalMap(_Model):
    """Where the measured shaft torque comes from."""

    dbc: Path | None = None
    message: str = "TorqueCell"
    signal: str = "TC_Torque"
    unit: Literal["N_m", "kN_m"] = "N_m"
    sign: Sign = 1
    offset_nm: float = Field(0.0, strict=True, allow_inf_nan=False, ge=-1e5, le=1e5,
                             description="added after sign and unit conversion")


class CellSignals(_Model):
    speed: SpeedSignalMap = SpeedSignalMap()
    torque: TorqueSignalMap = TorqueSignalMap()


class CanConfig(_Model):
    """CAN interface, catalogue, E2E and receive-side checking."""

    interface: str = Field("virtual", max_length=64, description="python-can interface: virtual, socketcan, remote, pcan, ...")
    channel: str = Field("vvdyno", min_length=1, max_length=256, description="vcan0 / can0, a virtual channel name, or ws://127.0.0.1:PORT/")
    bitrate: int = Field(1_000_000, strict=True, ge=10_000, le=10_000_000, description="bit/s, also used for the bus-load check")
    dbc: Path | None = Field(None, description="message catalogue; None = the packaged dbc/vvdyno.dbc")

    # --- end-to-end protection (AUTOSAR E2E Profile 2) ---
    e2e: bool = Field(True, strict=True, description="off needs supervisor.unsafe_acknowledge: [e2e]")
    e2e_exempt: tuple[str, ...] = Field((), max_length=256, description="messages received without E2E (e.g. a foreign torque cell)")
    data_ids: dict[str, tuple[Annotated[int, Field(strict=True)], ...]] = Field(
        default_factory=dict,
        description="per message: the 16-entry Profile 2 DataIDList; overrides the DBC attribute VVE2EDataIDList",
    )
    max_lost_frames: int = Field(
        3, strict=True, ge=0, le=6,
        description="counter gap of up to this many lost frames is accepted (and counted); a larger jump is rejected",
    )
    rate_check_factor: float | None = Field(
        3.0, strict=True, allow_inf_nan=False, gt=1.0, le=100.0,
        description="arrival rate above this multiple of the DBC cycle time = second sender; None disables "
        "(lockstep / replay faster than real time)",
    )
    rate_window_periods: int = Field(50, strict=True, ge=4, le=100_000, description="rate-check window, in nominal periods")

    # --- torque-cell signal mapping ---
    signals: CellSignals = CellSignals()

    # --- interface details ---
    receive_own_messages: bool = Field(False, strict=True)
    kernel_filters: bool = Field(True, strict=True, description="socketcan: kernel can_filters for the IDs we receive")
    error_frames: bool = Field(True, strict=True, description="socketcan: receive error frames")
    rx_buffer_bytes: int | None = Field(None, strict=True, ge=1, le=2**31 - 1, description="socketcan: SO_RCVBUF (the default holds a few hundred frames)")
    drain_max_frames: int = Field(64, strict=True, ge=1, le=100_000, description="frames handled per tick at most")
    busload_warn_fraction: float = Field(0.5, strict=True, allow_inf_nan=False, gt=0.0, le=1.0, description="bus-load warning threshold (worst case)")

    @field_validator("interface")
    @classmethod
    def _known_interface(cls, v: str) -> str:
        if v not in can.VALID_INTERFACES:
            raise ValueError(f"unknown python-can interface {v!r}; one of {sorted(can.VALID_INTERFACES)}")
        return v

    @field_validator("data_ids")
    @classmethod
    def _data_id_lists(cls, v: dict[str, tuple[int, ...]]) -> dict[str, tuple[int, ...]]:
        for name, ids in v.items():
            if len(ids) != 16:
                raise ValueError(f"data_ids.{name}: Profile 2 needs 16 data IDs (one per counter value), got {len(ids)}")
            bad = [i for i in ids if not 0 <= i <= 255]
            if bad:
                raise ValueError(f"data_ids.{name}: data IDs are one byte (0..255), got {bad}")
        return v

    @model_validator(mode="after")
    def _remote_on_loopback(self) -> "CanConfig":
        if self.interface == "remote":
            from urllib.parse import urlparse

            url = self.channel if "://" in self.channel else "ws://" + self.channel
            host = urlparse(url).hostname or ""
            if host not in ("127.0.0.1", "localhost", "::1"):
                raise ValueError(f"channel: the remote interface must stay on loopback (ws://127.0.0.1:PORT/), got {self.channel!r}")
        return self
