"""A live view of a running cell, listen-only on its bus (it never sends a frame): the controller's state and
fault, w and w_v, T_meas, U, dP, each message's frame rate against the DBC's cycle time, E2E rejections, gaps in
the daemon's command stream, and sparklines of speed and torque.

The bus: --interface/--channel, else the config's can: section when it names a real bus, else a running
`vvdyno-rt demo` of this user (it says where its loopback relay is), else vcan0 when it exists.
`--once` prints one snapshot after --window seconds (`--once --json`: one JSON object for scripts); without it the
view refreshes until Ctrl-C (`--json` without `--once`: one JSON line per window). Exit 0; 1 when no frame arrived
within --timeout (the bus is silent or not the cell's); 2 bad input or a bus that cannot be opened."""

from __future__ import annotations

import math
import sys
import time

from vvdyno_rt.cli.common import add_config_options, positive_float, print_json
from vvdyno_rt.cli.common_bus import add_bus_options, running_cell_bus

HELP = "live view of a running cell, listen-only on its bus (--once --json: one snapshot)"


def add_arguments(p) -> None:
    add_config_options(p)
    add_bus_options(p)
    p.add_argument("--once", action="store_true", help="print one snapshot after --window seconds and exit")
    p.add_argument("--json", action="store_true", help="JSON: one object (--once) or one line per window")
    p.add_argument("--window", type=positive_float, default=None, metavar="S",
                   help="frame-rate window and --once's listening time (default 1 s; with --once 0.5 s, so a "
                        "script has its snapshot within ~2 s of starting the command)")
    p.add_argument("--timeout", type=positive_float, default=5.0, metavar="S",
                   help="give up when no frame at all arrived within S seconds (default 5)")
    p.add_argument("--db", metavar="RUN.sqlite", help="the daemon's run database, read-only, for its overruns "
                   "(the bus does not carry them; default: a running demo's)")
    p.add_argument("--history", type=positive_float, default=30.0, metavar="S", help="seconds of sparkline (default 30)")


def run(args) -> int:
    cfg, iface, chan, source, db = running_cell_bus(args, "a monitor")
    from vvdyno_rt.bus.codec import Codec
    from vvdyno_rt.bus.factory import BusOpenError, open_bus
    from vvdyno_rt.runtime.monitor import ListenOnlyBus, Monitor, RunDbTail

    codec = Codec(cfg.can)
    try:
        # every ID (no kernel filters): a stray sender on the cell's bus is part of what an operator must see
        raw = open_bus(cfg.can.model_copy(update={"kernel_filters": False}), interface=iface, channel=chan,
                       receive_own_messages=False)
    except BusOpenError as e:
        print(f"vvdyno-rt monitor: {e}", file=sys.stderr)
        return 2
    bus = ListenOnlyBus(raw)
    del raw  # from here on the monitor holds only the receive-only view
    if args.window is None:
        args.window = 0.5 if args.once else 1.0
    t0 = time.monotonic()
    mon = Monitor(codec, window_s=args.window, history_s=args.history, t0=t0,
                  gap_periods=float(cfg.supervisor.gap_safe_periods))
    mon.db = RunDbTail(db) if db else None
    label = f"{iface}:{chan}"
    try:
        if args.once:
            return _once(args, bus, mon, label, source)
        return _live(args, bus, mon, label, source)
    except KeyboardInterrupt:
        return 0
    finally:
        bus.shutdown()


def _snap(mon, label: str, source: str, history: bool = True) -> dict:
    snap = mon.snapshot(time.monotonic(), history=history)
    snap["bus"], snap["bus_from"] = label, source
    if mon.db is not None:
        mon.db.poll()
        snap["daemon"] = mon.db.as_dict()
    return snap


def _listen(bus, mon, until: float) -> None:
    while True:
        left = until - time.monotonic()
        if left <= 0:
            return
        try:
            m = bus.recv(min(left, 0.05))
        except Exception as e:  # noqa: BLE001 - the bus went away (relay stopped, interface down)
            raise _BusGone(f"{type(e).__name__}: {e}") from e
        if m is not None:
            mon.feed(m, time.monotonic())


class _BusGone(RuntimeError):
    pass


def _wait_first(args, bus, mon) -> bool:
    end = time.monotonic() + args.timeout
    while mon.frames == 0 and time.monotonic() < end:
        _listen(bus, mon, min(end, time.monotonic() + 0.1))
    return mon.frames > 0


def _once(args, bus, mon, label: str, source: str) -> int:
    try:
        got = _wait_first(args, bus, mon)
        if got:
            _listen(bus, mon, mon.first_t + args.window)
    except _BusGone as e:
        print(f"vvdyno-rt monitor: bus {label}: {e}", file=sys.stderr)
        return 1
    snap = _snap(mon, label, source)
    if args.json:
        print_json(snap)
    else:
        _print_static(snap)
    if not got:
        print(f"vvdyno-rt monitor: no frame on {label} within {args.timeout:g} s", file=sys.stderr)
        return 1
    return 0


def _live(args, bus, mon, label: str, source: str) -> int:
    if not _wait_first(args, bus, mon):
        print(f"vvdyno-rt monitor: no frame on {label} within {args.timeout:g} s", file=sys.stderr)
        return 1
    if args.json or not sys.stdout.isatty():
        while True:  # one snapshot a window, as JSON lines (or plain text when piped)
            try:
                _listen(bus, mon, time.monotonic() + args.window)
            except _BusGone as e:
                print(f"vvdyno-rt monitor: bus {label}: {e}", file=sys.stderr)
                return 1
            snap = _snap(mon, label, source, history=not args.json)
            if args.json:
                print_json(snap)
            else:
                _print_static(snap)
    from rich.console import Console
    from rich.live import Live

    console = Console()
    with Live(console=console, refresh_per_second=4, screen=False) as live:
        while True:
            try:
                _listen(bus, mon, time.monotonic() + 0.25)
            except _BusGone as e:
                live.stop()
                print(f"vvdyno-rt monitor: bus {label}: {e}", file=sys.stderr)
                return 1
            snap = _snap(mon, label, source)
            live.update(render(snap))


# ---------------------------------------------------------------------- rendering (rich)
def _fmt(x, spec: str = ".1f", none: str = "-") -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return none
    if isinstance(x, bool):
        return "on" if x else "off"
    return format(x, spec)


def render(snap: dict):
    """A rich renderable of one snapshot: header, values, messages, sparklines."""
    from rich.console import Group
    from rich.table import Table
    from rich.text import Text

    from vvdyno_rt.runtime.monitor import sparkline

    c, v = snap["controller"], snap["values"]
    state = c["state"] or "no ControllerStatus"
    style = {"RUNNING": "bold green", "READY": "bold yellow", "FAULT": "bold white on red",
             "WAIT_SENSORS": "yellow", "STOPPING": "cyan"}.get(c["state"], "bold red")
    head = Text.assemble(("vvdyno-rt monitor ", "bold"), (f"{snap['bus']} ", "dim"), (f" {state} ", style))
    if c["fault"] and c["fault"] != "NONE":
        head.append(f"  fault {c['fault']} (code {c['fault_code']})", style="bold red")
    head.append(f"   t {snap['t_s']:.1f} s, listen-only", style="dim")

    vt = Table(show_header=False, box=None, pad_edge=False)
    for _ in range(4):
        vt.add_column(justify="right", style="dim")
        vt.add_column(justify="left")
    vt.add_row("w", f"{_fmt(v['w_rpm'])} rpm", "w_v", f"{_fmt(v['w_v_rpm'])} rpm",
               "w - w_v", f"{_fmt(v['speed_error_rpm'], '.2f')} rpm", "T_meas", f"{_fmt(v['t_meas_nm'])} N·m")
    vt.add_row("U", _fmt(v["u"], "+.3f"), "enable", _fmt(v["enable"]), "dP",
               f"{_fmt(v['dp_bar'])} bar ({_fmt(v['dp_psi'], '.0f')} psi)", "T_veh^", f"{_fmt(v['t_veh_hat_nm'])} N·m")
    vt.add_row("swash", _fmt(v["swash"], "+.3f"), "dyno faults", _fmt(v["dyno_fault_bits"], "d"),
               "cell status", _fmt(v["cell_status"], "d"), "cmd gaps seen",
               f"{snap['command_gaps']['count']} (≥ {snap['command_gaps']['threshold_ms']:g} ms)")

    mt = Table(title=f"frames, last {snap['window_s']:g} s", title_justify="left", box=None)
    for col, j in (("message", "left"), ("id", "left"), ("rate Hz", "right"), ("DBC Hz", "right"), ("", "left"),
                   ("frames", "right"), ("lost", "right"), ("E2E errors", "right"), ("max gap ms", "right")):
        mt.add_column(col, justify=j)
    for name, m in snap["messages"].items():
        rs = m["rate_status"]
        rst = {"ok": "green", "event": "dim", "missing": "bold red"}.get(rs, "yellow")
        errs = ", ".join(f"{k} {n}" for k, n in m["e2e"].items() if n) or "0"
        mt.add_row(name, m["id"], _fmt(m["rate_hz"], ".0f"), _fmt(m["expected_hz"], ".0f"), Text(rs, style=rst),
                   str(m["frames"]), str(m["lost_frames"]), Text(errs, style="green" if errs == "0" else "bold red"),
                   _fmt(m["max_gap_ms"], ".1f"))
    extra = Text(f"unknown IDs {snap['unknown_frames']}, error frames {snap['error_frames']}, "
                 f"ControlRequests {snap['control_requests']}", style="dim")
    d = snap.get("daemon")
    if d is not None:
        extra.append("\n")
        if d["ticks"]:
            extra.append(f"daemon (run database): {d['ticks']} ticks, overruns {d['overruns']} "
                         f"({100 * d['overrun_fraction']:.3f} %), missing ticks {d['missing_ticks']}", style="bold")
        else:
            extra.append(f"daemon run database {d['db']}: {d['error'] or 'no samples yet'}", style="dim")
    h = snap.get("history") or {}
    width = 60
    lines = []
    for key, label, unit in (("w_rpm", "w     ", "rpm"), ("w_v_rpm", "w_v   ", "rpm"), ("t_meas_nm", "T_meas", "N·m")):
        vals = [x if x is not None else math.nan for x in h.get(key, [])]
        fin = [x for x in vals if math.isfinite(x)]
        rng = f"{min(fin):.1f} … {max(fin):.1f} {unit}" if fin else "-"
        lines.append(Text.assemble((f"{label} ", "dim"), (sparkline(vals, width), "cyan"), (f"  {rng}", "dim")))
    tr = c.get("transitions") or []
    trt = Text("state changes: " + (", ".join(f"{x['t_s']:.1f} s {x['from'] or '?'}→{x['to']}" for x in tr[-4:]) or "none seen"),
               style="dim")
    return Group(head, vt, mt, extra, *lines, trt)


def _print_static(snap: dict) -> None:
    """One snapshot as text: rich on a terminal, plain (no escape codes) when piped."""
    from rich.console import Console

    Console(no_color=not sys.stdout.isatty(), width=120 if not sys.stdout.isatty() else None).print(render(snap))
