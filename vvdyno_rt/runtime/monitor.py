"""The operator's live view of a running cell, pure part: decode what is on the bus and aggregate it.

:class:`Monitor` is fed every received frame with the (monotonic) time it arrived and answers
:meth:`Monitor.snapshot`: the controller's state and fault (ControllerStatus), the live values (shaft speed and
torque from the torque cell, w_v and T_veh_hat from ControllerStatus, U and enable from DynoCommand, dP, swash
and fault bits from DynoStatus), each message's frame rate over the last window against the DBC's cycle time,
its E2E rejections (the same checks as the daemon's: CRC, counter, DLC, a second sender), the gaps in the
daemon's DynoCommand stream as seen on the bus, and a short history of speed and torque.

Nothing here transmits: a monitor is a listener. :class:`ListenOnlyBus` is the only bus object the command
holds; it forwards ``recv`` and ``shutdown`` and refuses ``send``. No clock is read here (time comes in), so the
aggregation is tested without a bus (tests/test_monitor.py) and with one (a running emulator + daemon pair).
"""

from __future__ import annotations

import json
import math
import os
import time
from collections import deque
from pathlib import Path
from typing import Any

import can

from vvdyno_rt.bus.catalogue import KIND_CELL, KIND_CONTROL_REQUEST, KIND_CONTROLLER_STATUS, KIND_DYNO_COMMAND, KIND_DYNO_STATUS

from vvdyno_rt.bus.codec import Codec

from vvdyno_rt.bus.rx import RxChecker
from vvdyno_rt.runtime.supervisor import Fault, State
from vvdyno_rt.units import PSI_PA, RPM_RAD_S

__all__ = ["ListenOnlyBus", "Monitor", "RunDbTail", "sparkline", "publish_bus", "unpublish_bus", "find_published_bus"]

#: E2E rejections shown per message (the REJECT_CATEGORIES a single message can have)
E2E_KINDS = ("bad_crc", "repeated_counter", "counter_jump", "second_sender", "bad_dlc", "decode_error")
SPARK = "▁▂▃▄▅▆▇█"


class ListenOnlyBus:
    """A receive-only view of a python-can bus: ``recv`` and ``shutdown``; ``send`` raises. The monitor holds
    only this, so no code path in it can put a frame on the bus."""

    __slots__ = ("_bus", "channel_info")

    def __init__(self, bus: can.BusABC) -> None:
        self._bus = bus
        self.channel_info = getattr(bus, "channel_info", "")

    def recv(self, timeout: float | None = None) -> can.Message | None:
        return self._bus.recv(timeout)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:  # noqa: ARG002
        raise PermissionError("vvdyno-rt monitor is listen-only: it never sends a frame")

    def shutdown(self) -> None:
        from vvdyno_rt.bus.factory import close_bus

        close_bus(self._bus)


def sparkline(values, width: int = 40) -> str:
    """``values`` (the newest last) as ``width`` block characters, scaled between their min and max; NaN and
    missing values are blanks. A constant series is a flat line in the middle."""
    vals = [v for v in values][-width:] if width > 0 else []
    finite = [v for v in vals if v is not None and math.isfinite(v)]
    if not finite:
        return " " * len(vals)
    lo, hi = min(finite), max(finite)
    out = []
    for v in vals:
        if v is None or not math.isfinite(v):
            out.append(" ")
        elif hi - lo <= 1e-12 * max(1.0, abs(hi)):
            out.append(SPARK[3])
        else:
            out.append(SPARK[min(len(SPARK) - 1, int((v - lo) / (hi - lo) * len(SPARK)))])
    return "".join(out)


class _MsgView:
    __slots__ = ("name", "frame_id", "cycle_ms", "checker", "arrivals", "frames", "last_t", "max_gap_s")

    def __init__(self, name: str, frame_id: int, cycle_ms: float | None, checker: RxChecker) -> None:
        self.name = name
        self.frame_id = frame_id
        self.cycle_ms = cycle_ms
        self.checker = checker
        self.arrivals: deque[float] = deque()
        self.frames = 0  # every frame on this ID, accepted or not
        self.last_t: float | None = None
        self.max_gap_s = 0.0


class Monitor:
    """Aggregates the frames of one bus. ``feed(msg, t)`` for each received frame (``t`` the monotonic second it
    arrived), ``snapshot(t)`` for the view. ``window_s``: the frame-rate window; ``history_s``/``history_dt_s``:
    the speed/torque history; ``gap_periods``: a DynoCommand gap at least this many of its cycle times is
    counted (the daemon's ``supervisor.gap_safe_periods`` is 3: such a gap makes it send the safe command)."""

    def __init__(self, codec: Codec, *, window_s: float = 1.0, history_s: float = 30.0, history_dt_s: float = 0.1,
                 gap_periods: float = 3.0, t0: float = 0.0) -> None:
        if not window_s > 0:
            raise ValueError(f"window_s must be > 0, got {window_s!r}")
        self.codec = codec
        self.window_s = float(window_s)
        self.history_dt_s = float(history_dt_s)
        self.gap_periods = float(gap_periods)
        self.t0 = t0
        self._by_id: dict[int, _MsgView] = {}
        for name, chk in codec.checkers.items():
            cyc = chk.message.cycle_time
            self._by_id[chk.frame_id] = _MsgView(name, chk.frame_id, float(cyc) if cyc else None, chk)
        self.db: RunDbTail | None = None  # the daemon's run database, when the command was given one
        self.unknown_frames = 0
        self.error_frames = 0
        self.frames = 0
        self.first_t: float | None = None
        self.last_t: float | None = None
        # newest decoded values (None until seen) and when
        self.w_rad_s: float | None = None
        self.t_meas_nm: float | None = None
        self.cell_status: int | None = None
        self.u: float | None = None
        self.enable: bool | None = None
        self.dp_pa: float | None = None
        self.swash: float | None = None
        self.dyno_fault_bits: int | None = None
        self.w_v_rad_s: float | None = None
        self.t_veh_hat_nm: float | None = None
        self.state: int | None = None
        self.fault_code: int | None = None
        self.status_t: float | None = None
        self.control_requests = 0
        self.last_enable_request: bool | None = None
        # the controller's state changes seen on the bus: (t, from, to, fault)
        self.transitions: list[tuple[float, str | None, str, str]] = []
        dc = codec.drive_command_message.cycle_time
        self.cmd_name = codec.drive_command_message.name
        self.cmd_period_s = (dc or 1.0) * 1e-3
        self.cmd_gaps = 0
        n = max(2, int(history_s / history_dt_s))
        self.history: deque[tuple[float, float, float, float]] = deque(maxlen=n)  # t, w rpm, w_v rpm, T_meas
        self._next_hist = -math.inf

    # ------------------------------------------------------------------ input
    def feed(self, msg: can.Message, t: float) -> None:
        self.frames += 1
        if self.first_t is None:
            self.first_t = t
        self.last_t = t
        if msg.is_error_frame:
            self.error_frames += 1
            return
        view = self._by_id.get(msg.arbitration_id)
        if view is None or msg.is_extended_id != view.checker.is_extended:
            self.unknown_frames += 1
            return
        view.frames += 1
        if view.last_t is not None:
            gap = t - view.last_t
            view.max_gap_s = max(view.max_gap_s, gap)
            if view.name == self.cmd_name and gap >= self.gap_periods * self.cmd_period_s:
                self.cmd_gaps += 1
        view.last_t = t
        view.arrivals.append(t)
        chk = view.checker
        # the E2E checks of the daemon's receive path; a ControlRequest's MAC is the daemon's business (the
        # monitor has no key): only its E2E protection is checked here
        try:
            values = RxChecker.check(chk, msg)
        except Exception:  # noqa: BLE001 - a frame never breaks the view
            values = None
        if values is None:
            return
        kind = chk.kind
        if kind == KIND_CELL:
            if values.speed_rad_s is not None:
                self.w_rad_s = values.speed_rad_s
            if values.torque_nm is not None:
                self.t_meas_nm = values.torque_nm
            self.cell_status = int(values.status)
            if t >= self._next_hist:
                self._next_hist = t + self.history_dt_s
                self.history.append((t, _rpm(self.w_rad_s), _rpm(self.w_v_rad_s), _f(self.t_meas_nm)))
        elif kind == KIND_DYNO_COMMAND:
            self.u, self.enable = float(values.u), bool(values.enable)
        elif kind == KIND_DYNO_STATUS:
            self.dp_pa, self.swash, self.dyno_fault_bits = float(values.dp_pa), float(values.swash), int(values.fault_bits)
        elif kind == KIND_CONTROLLER_STATUS:
            st = int(values.state)
            if st != self.state:
                self.transitions.append((t, _state_name(self.state) if self.state is not None else None,
                                         _state_name(st), _fault_name(int(values.fault_code))))
            self.state = st
            self.fault_code = int(values.fault_code)
            self.w_v_rad_s = float(values.w_v_rad_s)
            self.t_veh_hat_nm = float(values.t_veh_hat_nm)
            self.status_t = t
        elif kind == KIND_CONTROL_REQUEST:
            self.control_requests += 1
            self.last_enable_request = bool(values.enable)

    # ------------------------------------------------------------------ output
    def snapshot(self, t: float, *, history: bool = True) -> dict[str, Any]:
        """The view at monotonic time ``t``: JSON-ready (NaN for a value not seen yet becomes None)."""
        since = t - (self.first_t if self.first_t is not None else t)
        span = min(self.window_s, since) if since > 0 else 0.0
        msgs: dict[str, dict] = {}
        e2e_total = 0
        for v in self._by_id.values():
            while v.arrivals and v.arrivals[0] <= t - self.window_s:
                v.arrivals.popleft()
            st = v.checker.stats
            e2e = {k: int(getattr(st, k)) for k in E2E_KINDS}
            e2e_err = sum(e2e.values())
            e2e_total += e2e_err
            expected = 1000.0 / v.cycle_ms if v.cycle_ms else None
            rate = len(v.arrivals) / span if span > 0 else None
            if expected is None:
                rate_status = "event"
            elif not v.arrivals:
                rate_status = "missing"
            elif rate is not None and span >= 0.5 * self.window_s and abs(rate - expected) > 0.2 * expected:
                rate_status = "low" if rate < expected else "high"
            else:
                rate_status = "ok"
            msgs[v.name] = {
                "id": f"0x{v.frame_id:03X}", "cycle_ms": v.cycle_ms, "expected_hz": expected,
                "rate_hz": rate, "rate_status": rate_status, "frames": v.frames, "accepted": int(st.accepted),
                "lost_frames": int(st.lost_frames), "e2e": e2e, "e2e_errors": e2e_err,
                "e2e_status": "ok" if e2e_err == 0 else "errors",
                "last_age_s": (t - v.last_t) if v.last_t is not None else None,
                "max_gap_ms": v.max_gap_s * 1e3 if v.last_t is not None else None,
            }
        state = _state_name(self.state) if self.state is not None else None
        out: dict[str, Any] = {
            "t_s": t - self.t0,
            "window_s": self.window_s,
            "frames": self.frames,
            "controller": {
                "state": state, "fault": _fault_name(self.fault_code) if self.fault_code is not None else None,
                "fault_code": self.fault_code,
                "status_age_s": (t - self.status_t) if self.status_t is not None else None,
                "transitions": [{"t_s": tt - self.t0, "from": a, "to": b, "fault": f} for tt, a, b, f in self.transitions[-20:]],
            },
            "values": {
                "w_rpm": _rpm(self.w_rad_s), "w_v_rpm": _rpm(self.w_v_rad_s), "t_meas_nm": self.t_meas_nm,
                "t_veh_hat_nm": self.t_veh_hat_nm, "u": self.u, "enable": self.enable,
                "dp_bar": self.dp_pa * 1e-5 if self.dp_pa is not None else None,
                "dp_psi": self.dp_pa / PSI_PA if self.dp_pa is not None else None,
                "swash": self.swash, "dyno_fault_bits": self.dyno_fault_bits, "cell_status": self.cell_status,
                "speed_error_rpm": (_rpm(self.w_rad_s) - _rpm(self.w_v_rad_s))
                if self.w_rad_s is not None and self.w_v_rad_s is not None else None,
            },
            "messages": msgs,
            "e2e_errors": e2e_total,
            "command_gaps": {"count": self.cmd_gaps, "threshold_ms": self.gap_periods * self.cmd_period_s * 1e3,
                             "what": "DynoCommand gaps as this monitor received them: a daemon overrun or stall, "
                                     "the transport, or the monitor's own scheduling (the daemon's overruns: --db)"},
            "control_requests": self.control_requests,
            "unknown_frames": self.unknown_frames,
            "error_frames": self.error_frames,
        }
        if history:
            h = list(self.history)
            out["history"] = {"dt_s": self.history_dt_s, "t_s": [round(x[0] - self.t0, 3) for x in h],
                              "w_rpm": [x[1] for x in h], "w_v_rpm": [x[2] for x in h], "t_meas_nm": [x[3] for x in h]}
        return out


class RunDbTail:
    """The daemon's overruns from its live run database (read-only, only the rows added since the last call: a
    WAL database is read beside the logger that writes it). The bus does not carry overruns; the database does
    (``samples.flags`` bit 9, FLAG_OVERRUN of the loop, and the ticks the schedule skipped)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._rowid = 0
        self.rows = 0
        self.overrun_ticks = 0
        self.first_tick: int | None = None
        self.last_tick: int | None = None
        self.error: str | None = None

    def poll(self) -> None:
        import sqlite3

        from vvdyno_rt.flags import FLAG_OVERRUN

        if not self.path.exists():
            self.error = "not created yet"
            return
        try:
            con = sqlite3.connect(f"file:{self.path}?mode=ro", uri=True, timeout=0.05)
            try:
                r = con.execute("SELECT max(rowid), count(*), coalesce(sum((flags & ?) != 0), 0), min(tick), max(tick) "
                                "FROM samples WHERE rowid > ?", (FLAG_OVERRUN, self._rowid)).fetchone()
            finally:
                con.close()
        except sqlite3.Error as e:
            self.error = f"{type(e).__name__}: {e}"
            return
        self.error = None
        if r and r[0] is not None:
            self._rowid = int(r[0])
            self.rows += int(r[1])
            self.overrun_ticks += int(r[2])
            if self.first_tick is None:
                self.first_tick = int(r[3])
            self.last_tick = int(r[4])

    def as_dict(self) -> dict:
        ticks = (self.last_tick - self.first_tick + 1) if self.last_tick is not None else 0
        return {"db": str(self.path), "error": self.error, "ticks": ticks, "samples": self.rows,
                "overruns": self.overrun_ticks, "missing_ticks": ticks - self.rows if ticks else 0,
                "overrun_fraction": self.overrun_ticks / ticks if ticks else None}


def _f(x: float | None) -> float:
    return math.nan if x is None else float(x)


def _rpm(w: float | None) -> float | None:
    return None if w is None else w / RPM_RAD_S


def _state_name(s: int) -> str:
    try:
        return State(s).name
    except ValueError:
        return f"UNKNOWN({s})"


def _fault_name(c: int) -> str:
    try:
        return Fault(c).name
    except ValueError:
        return f"UNKNOWN({c})"


# ---------------------------------------------------------------------- where a running demo's bus is
def runtime_dir() -> Path:
    """Per-user directory where a running `demo` says which bus it uses ($XDG_RUNTIME_DIR/vvdyno-rt, else
    /tmp/vvdyno-rt-<uid>)."""
    base = os.environ.get("XDG_RUNTIME_DIR")
    return Path(base) / "vvdyno-rt" if base else Path(f"/tmp/vvdyno-rt-{os.getuid()}")


def publish_bus(interface: str, channel: str, db: str | None, duration_s: float | None) -> Path | None:
    """Write ``demo-<pid>.json`` (this process's bus) for `monitor` to find; None when it cannot be written."""
    d = runtime_dir()
    try:
        d.mkdir(mode=0o700, parents=True, exist_ok=True)
        p = d / f"demo-{os.getpid()}.json"
        tmp = p.with_suffix(".tmp")
        tmp.write_text(json.dumps({"pid": os.getpid(), "interface": interface, "channel": channel, "db": db,
                                   "duration_s": duration_s, "started": time.time()}))
        tmp.replace(p)
        return p
    except OSError:
        return None


def unpublish_bus(path: Path | None) -> None:
    if path is not None:
        try:
            path.unlink()
        except OSError:
            pass


def find_published_bus() -> dict | None:
    """The newest running demo's bus ({interface, channel, db, pid}), or None. Files of dead demos are ignored."""
    d = runtime_dir()
    best = None
    try:
        files = list(d.glob("demo-*.json"))
    except OSError:
        return None
    for p in files:
        try:
            info = json.loads(p.read_text())
            os.kill(int(info["pid"]), 0)
        except (OSError, ValueError, KeyError, TypeError):
            continue
        if best is None or info.get("started", 0) > best.get("started", 0):
            best = info
    return best
