"""Bus options shared by the commands that talk CAN."""

from __future__ import annotations

import os


def add_bus_options(p) -> None:
    p.add_argument("--interface", help="python-can interface (overrides can.interface): socketcan, virtual, remote, ...")
    p.add_argument("--channel", help="channel (overrides can.channel): vcan0, can0, ws://127.0.0.1:PORT/, ...")


def bus_overrides(args) -> list[str]:
    """--interface/--channel as config overrides, so they are validated like the file (e.g. remote on loopback)."""
    sets = []
    if getattr(args, "interface", None):
        sets.append(f"can.interface={args.interface}")
    if getattr(args, "channel", None):
        sets.append(f"can.channel={args.channel}")
    return sets


def vcan0_exists() -> bool:
    return os.path.exists("/sys/class/net/vcan0")


def open_codec_and_bus(cfg, command: str):
    """(codec, bus) for a validated config, or (None, None) after printing why the bus could not be opened."""
    import sys

    from ..bus.codec import Codec
    from ..bus.factory import BusOpenError, open_bus

    codec = Codec(cfg.can)
    try:
        return codec, open_bus(cfg.can)
    except BusOpenError as e:
        print(f"vvdyno-rt {command}: {e}", file=sys.stderr)
        return None, None
