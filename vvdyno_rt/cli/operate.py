"""Operate a running daemon from the test cell with the authenticated ControlRequest (docs/can.md#e2e-and-authentication):

    enable   send the enable and keep it alive while this command runs (refreshed every enable_timeout_ms / 4);
             Ctrl-C or SIGTERM sends the stop request; killed outright it stops refreshing and the daemon lets the
             enable expire after supervisor.enable_timeout_ms (the safe command). It prints every change of the
             controller's state; when the controller faults it names the fault, stops and exits 1.
    disable  one stop request (enable 0): RUNNING -> READY, the safe command
    reset    a reset pulse for a latched FAULT (enable off): accepted when the state leaves FAULT, else refused (the
             daemon's reset_refused event in its run database and journal says why: the cause still present)
    status   the controller's state and fault from ControllerStatus

The key: --key-file, else can.control_key_file of the configuration (the daemon's). The bus: --interface/--channel,
else the configuration's can: section when it names a real bus, else a running `vvdyno-rt demo` of this user, else
vcan0. Each line printed is also a JSON object with --json (the operator's name, --operator, in each).
Exit 0 done; 1 no ControllerStatus within --timeout, the enable not honoured within --timeout (a wrong key, a
fault, sensors not ready), a reset refused, or the controller faulted while enabled; 2 bad input.
"""

from __future__ import annotations

import datetime as _dt
import signal
import sys
import threading
import time

from vvdyno_rt.cli.common import add_config_options, positive_float, print_json
from vvdyno_rt.cli.common_bus import add_bus_options, running_cell_bus
from vvdyno_rt.units import RPM_RAD_S

HELP = "enable / disable / reset / status of a running daemon (authenticated ControlRequest)"
ACTIONS = ("enable", "disable", "reset", "status")


def add_arguments(p) -> None:
    p.add_argument("action", choices=ACTIONS, help="enable (kept alive while this runs), disable, reset, status")
    add_config_options(p)
    add_bus_options(p)
    p.add_argument("--key-file", metavar="PATH", help="the AES-128 control key (default: can.control_key_file)")
    p.add_argument("--operator", default="", metavar="NAME", help="who operates (printed with every line)")
    p.add_argument("--timeout", type=positive_float, default=5.0, metavar="S",
                   help="wait this long for ControllerStatus, for RUNNING after enable, for the reset (default 5)")
    p.add_argument("--for", dest="for_s", type=positive_float, default=None, metavar="S",
                   help="enable: keep the enable alive this long, then send the stop request (default: until Ctrl-C)")
    p.add_argument("--json", action="store_true", help="one JSON object per line")


class _Status:
    """The newest ControllerStatus, received on a thread (the frames keep coming while the main thread waits)."""

    def __init__(self, bus, codec):  # noqa: ANN001
        from vvdyno_rt.bus.rx import RxState

        self.bus, self.rx = bus, RxState(codec)
        self.stop = False
        self.error: str | None = None
        self.thread = threading.Thread(target=self._run, name="operate-rx", daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self.stop:
            try:
                m = self.bus.recv(0.05)
            except Exception as e:  # noqa: BLE001 - the bus went away
                self.error = f"{type(e).__name__}: {e}"
                return
            if m is not None:
                self.rx(m)

    def newest(self):  # noqa: ANN201 - ControllerStatusRx | None
        return self.rx.controller_status

    def seq(self) -> int:
        return self.rx.controller_status_seq


def _names(cs) -> tuple[str, str]:  # noqa: ANN001
    from vvdyno_rt.flags import Fault, State

    try:
        state = State(int(cs.state)).name
    except ValueError:
        state = f"state {int(cs.state)}"
    try:
        fault = Fault(int(cs.fault_code)).name
    except ValueError:
        fault = f"fault {int(cs.fault_code)}"
    return state, fault


class _Out:
    def __init__(self, args) -> None:  # noqa: ANN001
        self.json, self.operator, self.action = args.json, args.operator, args.action

    def __call__(self, event: str, text: str, **detail) -> None:
        if self.json:
            print_json({"event": event, "action": self.action, "operator": self.operator,
                        "utc": _dt.datetime.now(_dt.timezone.utc).isoformat(), **detail})
        else:
            who = f" [{self.operator}]" if self.operator else ""
            print(f"vvdyno-rt operate {self.action}{who}: {text}", flush=True)


def _wait(status: _Status, pred, timeout_s: float, seq_after: int = -1):  # noqa: ANN001, ANN202
    """The first ControllerStatus newer than seq_after for which pred holds, or None after timeout_s."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end and status.error is None:
        cs = status.newest()
        if cs is not None and status.seq() > seq_after and pred(cs):
            return cs
        time.sleep(0.01)
    return None


def _sync(bus, client, enable: bool = False) -> None:  # noqa: ANN001
    """A new sender's E2E counter starts at 0: the daemon's counter check drops (and counts) the first frame that
    does not continue the last sender's sequence. This frame takes that place -- a stop request, or with
    `enable` an enable -- so the requests after it are the ones that count (a reset edge is not lost)."""
    bus.send(client.request(enable))
    time.sleep(0.02)


def run(args) -> int:
    from vvdyno_rt.bus.auth import ControlClient
    from vvdyno_rt.bus.codec import Codec
    from vvdyno_rt.bus.config import read_control_key
    from vvdyno_rt.bus.factory import BusOpenError, open_bus
    from vvdyno_rt.errors import InputError
    from vvdyno_rt.flags import State

    cfg, iface, chan, source, _ = running_cell_bus(args, "operate")
    out = _Out(args)
    key = None
    if args.action != "status":
        key_path = args.key_file or cfg.can.control_key_file
        if key_path is None:
            raise InputError("--key-file: no control key (give --key-file, or set can.control_key_file): the daemon "
                             "refuses unauthenticated ControlRequests")
        try:
            key = read_control_key(key_path)
        except ValueError as e:
            raise InputError(f"--key-file: {e}") from None
    codec = Codec(cfg.can)
    try:
        bus = open_bus(cfg.can, interface=iface, channel=chan, receive_own_messages=False)
    except BusOpenError as e:
        print(f"vvdyno-rt operate: {e}", file=sys.stderr)
        return 2
    status = _Status(bus, codec)
    client = ControlClient(codec, key)
    stop = threading.Event()

    def on_signal(signum, _frame):  # noqa: ANN001
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        cs = _wait(status, lambda c: True, args.timeout)
        if cs is None:
            why = status.error or f"no ControllerStatus within {args.timeout:g} s on {iface}:{chan} ({source})"
            print(f"vvdyno-rt operate: {why}: is the daemon running on this bus?", file=sys.stderr)
            return 1
        state, fault = _names(cs)
        if args.action == "status":
            out("status", f"{state}" + (f", fault {fault}" if cs.fault_code else ""), state=state, fault=fault,
                fault_code=int(cs.fault_code), w_v_rpm=round(cs.w_v_rad_s / RPM_RAD_S, 2),
                bus=f"{iface}:{chan}")
            return 0
        if args.action == "disable":
            for _ in range(3):  # a lost frame must not leave it enabled: three stop requests, 10 ms apart
                bus.send(client.request(False))
                time.sleep(0.01)
            cs = _wait(status, lambda c: int(c.state) != State.RUNNING, args.timeout, status.seq())
            state, fault = _names(cs) if cs is not None else ("?", "?")
            out("disabled", f"stop request sent; the controller is {state}", state=state)
            return 0 if cs is not None else 1
        if args.action == "reset":
            if int(cs.state) != State.FAULT:
                out("reset", f"nothing to reset: the controller is {state}", state=state)
                return 0
            _sync(bus, client)
            bus.send(client.request(False, True))
            time.sleep(0.05)
            seq = status.seq()
            bus.send(client.request(False, False))
            cs2 = _wait(status, lambda c: int(c.state) != State.FAULT, min(args.timeout, 1.0), seq)
            if cs2 is None:
                print(f"vvdyno-rt operate reset: refused: the controller is still FAULT {fault} (its cause is still "
                      "present, the shaft too fast, or the key wrong: the daemon's reset_refused / control_refused "
                      "event says which)", file=sys.stderr)
                return 1
            out("reset", f"accepted: FAULT {fault} -> {_names(cs2)[0]}", fault=fault, state=_names(cs2)[0])
            return 0
        # enable: refresh every enable_timeout_ms / 4 until stopped, killed, --for, or a fault
        period = max(0.01, cfg.supervisor.enable_timeout_ms / 4000.0)
        t_end = None if args.for_s is None else time.monotonic() + args.for_s
        t_start = time.monotonic()
        last_state = None
        running_seen = False
        _sync(bus, client, enable=True)
        out("enable", f"enable sent, refreshed every {period * 1e3:.0f} ms; Ctrl-C to stop", refresh_ms=period * 1e3)
        while not stop.is_set() and (t_end is None or time.monotonic() < t_end):
            bus.send(client.request(True))
            cs = status.newest()
            if cs is not None:
                st, fl = _names(cs)
                if st != last_state:
                    out("state", st + (f" (fault {fl})" if cs.fault_code else ""), state=st, fault=fl)
                    last_state = st
                if int(cs.state) == State.RUNNING:
                    running_seen = True
                if int(cs.state) == State.FAULT and (running_seen or time.monotonic() - t_start > 0.5):
                    print(f"vvdyno-rt operate enable: the controller is in FAULT {fl}: enable stopped; clear the "
                          "cause, then `vvdyno-rt operate reset`", file=sys.stderr)
                    bus.send(client.request(False))
                    return 1
            if not running_seen and time.monotonic() - t_start > args.timeout:
                print(f"vvdyno-rt operate enable: no RUNNING within {args.timeout:g} s (state {last_state}): the key "
                      "refused (the daemon counts control_refused), sensors not ready, or the enable not honoured",
                      file=sys.stderr)
                bus.send(client.request(False))
                return 1
            if status.error is not None:
                print(f"vvdyno-rt operate enable: the bus failed: {status.error}", file=sys.stderr)
                return 1
            stop.wait(period)
        bus.send(client.request(False))
        out("disabled", "stop request sent", state=last_state)
        return 0
    finally:
        for s_, h in old.items():
            signal.signal(s_, h)
        status.stop = True
        status.thread.join(1.0)
        bus.shutdown()
