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
