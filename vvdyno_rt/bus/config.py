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

import os
import stat
from pathlib import Path
from typing import Annotated, Any, Literal

import can
from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, field_validator, model_validator
from pydantic_core import PydanticCustomError

from vvdyno_rt.flags import CELL_STATUS_BITS, DYNO_FAULT_BITS

__all__ = ["CanConfig", "SpeedSignalMap", "TorqueSignalMap", "CellSignals", "CellStatusMap", "DriveProfile",
           "DriveCommandMap", "DriveStatusMap", "StatusBit", "CELL_MEANINGS", "DRIVE_MEANINGS", "read_control_key",
           "write_control_key"]

#: message names of our own catalogue (dbc/vvdyno.dbc)
OWN_MESSAGES = ("TorqueCell", "DynoCommand", "ControlRequest", "DynoStatus", "ControllerStatus")


def _not_bool(v: Any) -> Any:
    if isinstance(v, bool):
        raise PydanticCustomError("strict_number", "expected a number, not a bool")
    return v


Sign = Annotated[Literal[1, -1], BeforeValidator(_not_bool)]


def read_control_key(path: str | Path) -> bytes:
    """The 16-byte AES-128 key of ControlRequest authentication from ``path`` (16 raw bytes, or 32 hex digits
    with optional surrounding whitespace). Raises ValueError (naming the file) when the file is missing, not a
    regular file, owned by someone other than root or us, readable/writable by group or others, or malformed."""
    p = Path(path)
    try:
        fd = os.open(p, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0))
    except OSError as e:
        raise ValueError(f"cannot open control key file {p}: {e.strerror or e}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise ValueError(f"control key file {p} is not a regular file")
        if st.st_mode & 0o077:
            raise ValueError(f"control key file {p} is accessible by group/others (mode {stat.S_IMODE(st.st_mode):04o}): "
                             "chmod 600 it (root-only)")
        if st.st_uid not in (0, os.geteuid()):
            raise ValueError(f"control key file {p} is owned by uid {st.st_uid}, not by root (or this user)")
        data = os.read(fd, 4097)
    finally:
        os.close(fd)
    if len(data) == 16:
        return bytes(data)
    text = data.strip()
    if len(text) == 32:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    raise ValueError(f"control key file {p}: expected a 128-bit AES key, 16 raw bytes or 32 hex digits "
                     f"(got {len(data)} bytes)")


def write_control_key(path: str | Path, key: bytes | None = None) -> bytes:
    """Create ``path`` (mode 0600, refused if it exists) holding ``key`` (default: 16 random bytes) as 32 hex
    digits; returns the key. The automation system and the daemon both read it (read_control_key)."""
    key = os.urandom(16) if key is None else bytes(key)
    if len(key) != 16:
        raise ValueError(f"AES-128 key: 16 bytes, got {len(key)}")
    fd = os.open(Path(path), os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    try:
        os.write(fd, key.hex().encode("ascii") + b"\n")
    finally:
        os.close(fd)
    return key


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


#: what a cell status bit can mean: our TorqueCell TC_Status layout, bit i = CELL_MEANINGS[i]; a cell frame with any
#: of them set is not used (counted cell_status_bad; the supervisor's CELL_IMPLAUSIBLE)
CELL_MEANINGS = tuple(CELL_STATUS_BITS.values())
#: what a drive status bit can mean: our DynoStatus DS_FaultBits layout, bit i = DRIVE_MEANINGS[i]; any set is the
#: supervisor's DYNO_FAULT naming them
DRIVE_MEANINGS = tuple(DYNO_FAULT_BITS.values())


class StatusBit(_Model):
    """One condition of a device's status, by meaning: set when `signal` (default: the map's status signal) is
    nonzero, or when its bit `bit` is 1; `active_low` when the device reports the opposite (a "ready" bit that is 1
    when ready means "not ready" when it is 0)."""

    means: str = Field(..., description="one of the meanings the section lists")
    signal: str | None = Field(None, description="the signal; None = the map's status signal")
    bit: int | None = Field(None, strict=True, ge=0, le=63, description="bit of the signal; None = the signal is nonzero")
    active_low: bool = Field(False, strict=True)


def _check_meanings(bits: tuple[StatusBit, ...] | None, allowed: tuple[str, ...], default_signal: str | None,
                    where: str) -> None:
    if bits is None:
        return
    for i, b in enumerate(bits):
        if b.means not in allowed:
            raise ValueError(f"{where}.bits[{i}].means: {b.means!r} is not a meaning this side knows; one of {list(allowed)}")
        if b.signal is None and default_signal is None:
            raise ValueError(f"{where}.bits[{i}]: no signal (give bits[{i}].signal or the map's status signal)")
        if b.signal is None and b.bit is None:
            raise ValueError(f"{where}.bits[{i}]: a bit of the status signal needs `bit`")


class CellStatusMap(_Model):
    """The torque cell's status bits, by meaning, in the cell's own frames (the speed and torque messages: a bit
    is looked up in the one that has its signal, and a frame whose bits say invalid is not used). Default: our
    TC_Status layout, in the cell message that has a TC_Status signal."""

    signal: str | None = Field(None, description="the status signal of bits without one; None = TC_Status when a "
                               "cell message has it")
    bits: tuple[StatusBit, ...] | None = Field(None, max_length=64, description="None = our TC_Status layout "
                                               "(bit i = CELL_MEANINGS[i])")

    @model_validator(mode="after")
    def _meanings(self) -> "CellStatusMap":
        _check_meanings(self.bits, CELL_MEANINGS, self.signal, "can.signals.status")
        return self


class CellSignals(_Model):
    speed: SpeedSignalMap = SpeedSignalMap()
    torque: TorqueSignalMap = TorqueSignalMap()
    status: CellStatusMap = CellStatusMap()
    e2e: bool = Field(True, strict=True, description="the cell's messages carry E2E (with can.e2e); false: a cell "
                      "without (a frozen frame cannot be told from a new one: check warns)")


class DriveCommandMap(_Model):
    """The command the drive (or valve controller) takes: U (normalized -1..1) as `u_signal` = u_sign * U *
    u_full_scale in the DBC's unit, and an enable signal (None: the drive has none; the safe command is then U = 0
    alone)."""

    dbc: Path | None = None
    message: str = "DynoCommand"
    u_signal: str = "DC_U"
    u_full_scale: float = Field(1.0, strict=True, allow_inf_nan=False, gt=0.0, le=1e9,
                                description="the DBC value of U = 1 (100 for a percent signal)")
    u_sign: Sign = 1
    enable_signal: str | None = "DC_Enable"
    enable_on: int = Field(1, strict=True, ge=0, le=2**32 - 1)
    enable_off: int = Field(0, strict=True, ge=0, le=2**32 - 1)

    @model_validator(mode="after")
    def _distinct(self) -> "DriveCommandMap":
        if self.enable_signal is not None and self.enable_on == self.enable_off:
            raise ValueError("can.drive.command: enable_on and enable_off must differ")
        return self


class DriveStatusMap(_Model):
    """What the drive reports: the pressure difference ΔP (`dp_signal` in `dp_unit`, value_pa = dp_sign * value *
    unit + dp_offset_pa), the measured displacement (optional) and its status bits by meaning."""

    dbc: Path | None = None
    message: str = "DynoStatus"
    dp_signal: str = "DS_DeltaP"
    dp_unit: Literal["bar", "Pa", "kPa", "MPa", "psi"] = "bar"
    dp_sign: Sign = 1
    dp_offset_pa: float = Field(0.0, strict=True, allow_inf_nan=False, ge=-1e8, le=1e8)
    swash_signal: str | None = Field("DS_Swash", description="measured displacement; None = not reported")
    swash_full_scale: float = Field(1.0, strict=True, allow_inf_nan=False, gt=0.0, le=1e9)
    swash_sign: Sign = 1
    bits_signal: str | None = Field("DS_FaultBits", description="the status signal the bits without a signal of "
                                    "their own are read from")
    bits: tuple[StatusBit, ...] | None = Field(None, max_length=64, description="None = our DS_FaultBits layout "
                                               "(bit i = DRIVE_MEANINGS[i])")

    @model_validator(mode="after")
    def _meanings(self) -> "DriveStatusMap":
        _check_meanings(self.bits, DRIVE_MEANINGS, self.bits_signal, "can.drive.status")
        if self.bits is None and self.bits_signal is None:
            raise ValueError("can.drive.status: no status bits (bits_signal None and no bits): the drive's "
                             "emergency stop would go unseen")
        return self


class DriveProfile(_Model):
    """The drive's command and status frames (a device profile: config/devices/)."""

    command: DriveCommandMap = DriveCommandMap()
    status: DriveStatusMap = DriveStatusMap()
    e2e: bool = Field(True, strict=True, description="the drive's messages carry E2E (with can.e2e)")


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

    # --- ControlRequest authentication (AUTOSAR SecOC-style, see the DBC comment of ControlRequest) ---
    control_auth: bool = Field(True, strict=True, description="ControlRequest must carry a valid MAC and fresh freshness "
                               "value; off needs supervisor.unsafe_acknowledge: [control_auth]")
    control_key_file: Path | None = Field(None, description="AES-128 key (16 raw bytes or 32 hex digits), a root-only file "
                                          "(mode 0600/0400); None: every ControlRequest is refused (benches: --autostart)")
    control_freshness_window_ms: float = Field(
        1000.0, strict=True, allow_inf_nan=False, ge=1.0, le=60_000.0,
        description="a ControlRequest's freshness value (sender's clock, ms) must be within this of ours")

    # --- device profiles: the torque cell's signals and the drive's frames ---
    signals: CellSignals = CellSignals()
    drive: DriveProfile = DriveProfile()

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

    @field_validator("control_key_file")
    @classmethod
    def _key_file_usable(cls, v: Path | None) -> Path | None:
        if v is not None:
            read_control_key(v)  # refused now (exit 2 naming can.control_key_file), not at the first request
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
