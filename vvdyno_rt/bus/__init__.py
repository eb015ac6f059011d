"""CAN I/O: DBC codec with AUTOSAR E2E Profile 2, bus factory, RX drain, bus load.

``hub`` (a python-can-remote server for two processes without kernel CAN) is imported
lazily so ``python -m vvdyno_rt.bus.hub`` runs cleanly.
"""

from .busload import BusLoad, MessageLoad, bus_load, bus_load_for_config, bus_load_from_dbc, frame_bits
from .codec import (
    CONTROLLER_STATES,
    KIND_CELL,
    KIND_CONTROL_REQUEST,
    KIND_CONTROLLER_STATUS,
    KIND_DYNO_COMMAND,
    KIND_DYNO_STATUS,
    REJECT_CATEGORIES,
    CellRx,
    Codec,
    ControllerStatusRx,
    ControlRequestRx,
    DrainStats,
    DynoCommandRx,
    DynoStatusRx,
    RxChecker,
    RxFrame,
    RxState,
    RxStats,
    TxStats,
    default_dbc_path,
    drain,
    load_dbc,
)
from .config import CanConfig, CellSignals, SpeedSignalMap, TorqueSignalMap
from .factory import BusOpenError, close_bus, open_bus

__all__ = [
    "BusLoad", "MessageLoad", "bus_load", "bus_load_for_config", "bus_load_from_dbc", "frame_bits",
    "CONTROLLER_STATES", "KIND_CELL", "KIND_CONTROL_REQUEST", "KIND_CONTROLLER_STATUS", "KIND_DYNO_COMMAND",
    "KIND_DYNO_STATUS", "REJECT_CATEGORIES", "CellRx", "Codec", "ControllerStatusRx", "ControlRequestRx",
    "DrainStats", "DynoCommandRx", "DynoStatusRx", "RxChecker", "RxFrame", "RxState", "RxStats", "TxStats",
    "default_dbc_path", "drain", "load_dbc",
    "CanConfig", "CellSignals", "SpeedSignalMap", "TorqueSignalMap",
    "BusOpenError", "close_bus", "open_bus",
    "CanHub", "HubError", "can_hub",
]


def __getattr__(name: str):
    if name in ("CanHub", "HubError", "can_hub"):
        from . import hub

        return getattr(hub, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
