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

    from vvdyno_rt.bus.codec import Codec
    from vvdyno_rt.bus.factory import BusOpenError, open_bus

    codec = Codec(cfg.can)
    try:
        return codec, open_bus(cfg.can)
    except BusOpenError as e:
        print(f"vvdyno-rt {command}: {e}", file=sys.stderr)
        return None, None


# ----------------------------------------------------------------------------- procedures through the processes
ARPHRD_CAN = 280  # /sys/class/net/<dev>/type of a CAN device (linux/if_arp.h)
EMULATOR_BUSES = ("socketcan on a virtual CAN device (vcan)", "remote (the loopback hub)", "virtual")


def emulator_bus_refusal(interface: str, channel: str | None, sysfs: str = "/sys/class/net") -> str | None:
    """Why a procedure's emulator must not start on this bus, or None. A procedure over a bus starts the plant
    emulator: an emulated torque cell and drive beside a real rig's would be read and commanded as the plant. Only
    buses that cannot reach hardware are accepted: python-can's in-process `virtual`, `remote` (the config keeps it
    on loopback: the project's hub), and `socketcan` on a virtual CAN device -- one the kernel lists under
    /sys/devices/virtual/net with the CAN link type, whatever its name (a real can0 renamed vcan0 is refused)."""
    if interface in ("virtual", "remote"):
        return None
    what = (f"--interface {interface}" + (f" --channel {channel}" if channel else "")
            + " is not a virtual bus: a procedure over a bus starts the plant emulator, which would put an emulated"
              " torque cell and drive on a real rig's bus beside the real ones")
    alt = f"; use {', '.join(EMULATOR_BUSES)} (procedures on a real rig are not built yet: docs/limits.md#known-limits)"
    if interface != "socketcan":
        return what + alt
    dev = os.path.join(sysfs, str(channel))
    if not os.path.exists(dev):
        return f"--interface socketcan --channel {channel}: no such network device (expected a vcan device, e.g. vcan0)"
    try:
        with open(os.path.join(dev, "type"), encoding="ascii") as f:
            link_type = int(f.read().strip())
    except (OSError, ValueError):
        link_type = None
    real = os.path.realpath(dev)
    if link_type != ARPHRD_CAN:
        return (f"--interface socketcan --channel {channel}: not a CAN device (link type {link_type}, expected "
                f"{ARPHRD_CAN})")
    if "/devices/virtual/" not in real + "/":
        return what + f" ({real} is a hardware device)" + alt
    return None


def runner_options_error(args) -> str | None:
    """verify / identify --interface [--channel]: what is wrong with the pair, or None (before any process)."""
    if args.channel and not args.interface:
        return "--channel needs --interface (e.g. socketcan, or remote for the loopback hub)"
    if args.interface and args.interface != "remote" and not args.channel:
        return f"--interface {args.interface} needs --channel (e.g. vcan0)"
    if args.interface:
        return emulator_bus_refusal(args.interface, args.channel)
    return None


class ProcessRunner:
    """Context manager: a procedures/bus_runner.py BusRunner for --interface/--channel (remote without --channel: a loopback
    hub of its own, stopped on exit), or None without --interface (offline)."""

    def __init__(self, args, hub_name: str) -> None:  # noqa: ANN001
        self.args, self.hub_name, self.hub, self.runner = args, hub_name, None, None

    def __enter__(self):  # noqa: ANN204
        if not self.args.interface:
            return None
        from vvdyno_rt.procedures.bus_runner import BusRunner

        chan = self.args.channel
        if self.args.interface == "remote" and not chan:
            from vvdyno_rt.bus.hub import CanHub

            self.hub = CanHub(self.hub_name, rt_priority=60)
            chan = self.hub.start()
        self.runner = BusRunner(self.args.interface, chan)
        return self.runner

    def __exit__(self, *exc) -> None:  # noqa: ANN002
        if self.hub is not None:
            self.hub.stop()


def pick_bus(args, cfg) -> tuple[str, str, str, str | None]:
    """The bus of a running cell for monitor / operate: (interface, channel, where it came from, run database or
    None) -- --interface/--channel, else the config's can: section when it names a real bus, else a running demo of
    this user, else vcan0."""
    from vvdyno_rt.runtime.monitor import find_published_bus

    db = getattr(args, "db", None)
    if args.interface:
        return cfg.can.interface, cfg.can.channel, "--interface", db
    if cfg.can.interface != "virtual":
        return cfg.can.interface, cfg.can.channel, "config can:", db
    demo = find_published_bus()
    if demo is not None:
        return demo["interface"], demo["channel"], f"running demo (pid {demo['pid']})", db or demo.get("db")
    if vcan0_exists():
        return "socketcan", "vcan0", "vcan0", db
    from vvdyno_rt.errors import InputError

    raise InputError("no bus found: give --interface and --channel (e.g. --interface socketcan --channel can0); "
                     "no running demo and no vcan0 found")


def running_cell_bus(args, who: str):
    """monitor / operate: the validated config and the bus of the running cell, (cfg, interface, channel, where it
    came from, run database or None). --interface/--channel are validated as the config's can: fields (a remote relay
    must be on loopback); `virtual` is refused, since it lives inside one process and `who` runs in another."""
    from vvdyno_rt.cli.common import load_controller
    from vvdyno_rt.errors import InputError

    args.sets = list(args.sets) + bus_overrides(args)
    cfg = load_controller(args, codec=True)
    iface, chan, source, db = pick_bus(args, cfg)
    if iface == "virtual" and source == "--interface":
        raise InputError(f"--interface virtual: python-can's virtual bus lives inside one process; {who} in another "
                         "process would not reach the daemon (use socketcan, remote or a hardware interface)")
    return cfg, iface, chan, source, db
