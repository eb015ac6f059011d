"""CAN I/O: the message catalogue (catalogue.py), transmit (tx.py) and receive (rx.py) with AUTOSAR E2E Profile 2
(e2e.py), the ControlRequest's authentication (auth.py), the codec over them (codec.py), the bus factory, bus
load and the loopback hub.

The names below are imported lazily (PEP 562), so `vvdyno_rt.bus.config` (the pydantic model the main
config embeds) does not pull cantools and python-can into every process that only reads a config.
"""

from __future__ import annotations

import importlib

_WHERE = {
    **{n: "busload" for n in ("BusLoad", "MessageLoad", "bus_load", "bus_load_for_config", "bus_load_from_dbc", "frame_bits")},
    **{n: "catalogue" for n in ("CONTROLLER_STATES", "KIND_CELL", "KIND_CONTROL_REQUEST", "KIND_CONTROLLER_STATUS", "KIND_DYNO_COMMAND", "KIND_DYNO_STATUS", "REJECT_CATEGORIES", "CellRx", "ControllerStatusRx", "ControlRequestRx", "DynoCommandRx", "DynoStatusRx", "RxFrame", "default_dbc_path", "load_dbc",)},
    **{n: "codec" for n in ("Codec",)},
    **{n: "rx" for n in ("DrainStats", "RxChecker", "RxState", "RxStats", "drain",)},
    **{n: "tx" for n in ("TxStats",)},
    **{n: "config" for n in ("CanConfig", "CellSignals", "SpeedSignalMap", "TorqueSignalMap")},
    **{n: "factory" for n in ("BusOpenError", "close_bus", "open_bus")},
    **{n: "hub" for n in ("CanHub", "HubError", "can_hub")},
}

__all__ = sorted(_WHERE)


def __getattr__(name: str):
    mod = _WHERE.get(name)
    if mod is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{mod}"), name)


def __dir__() -> list[str]:
    return __all__
