"""BusIO: the CAN bus as the daemon's source and sink, as PlantIO (offline/sim.py) is the sim's plant.

    read(now, r)              drain RX without blocking (every frame checked and counted, the newest of each
                              message kept in RxState) into the tick's Reading: the cell's sample (new or held),
                              dP, the drive's fault bits and its status's age, another controller's commands,
                              the operator's enable and reset, the cell's status and plausibility, the E2E
                              error count, the bus's health
    write_command(u, running) DynoCommand (the enable bit is `running`)
    write_status(...)         ControllerStatus

What the bus does not say (the loop's clock and gaps, the supervisor's stop, the telemetry's health) the daemon
adds to the Reading itself (runtime/daemon.py). Nothing here allocates per tick beyond what python-can and cantools
do, logs, or touches the disk.
"""

from __future__ import annotations

import can

from vvdyno_rt.bus.codec import Codec
from vvdyno_rt.bus.rx import DrainStats, RxState, drain
from vvdyno_rt.runtime.tick import Reading

_INF = float("inf")
BUS_ERRORS = (can.CanError, OSError, ValueError)  # what python-can's send / recv raise on a bus in trouble


class BusIO:
    """One bus, its codec and the receive state. `errors` counts send/receive failures, `last_error` the newest;
    `push_frame(msg, is_rx)` (the raw CAN log) sees every frame received and sent."""

    def __init__(self, bus: can.BusABC, codec: Codec, rx: RxState, *, dp_nominal_pa: float, drain_max_frames: int,
                 push_frame=None):
        self.bus = bus
        self.codec = codec
        self.rx = rx
        self.dp_nominal_pa = dp_nominal_pa
        self.drain_max_frames = drain_max_frames
        self.push_frame = push_frame
        self.drain_stats = DrainStats()
        self.errors = 0
        self.last_error = ""
        self.error_this_tick = False  # a send that failed: the next Reading says the bus is not ok
        self.drain_ok = True  # this tick's drain went through
        self.cells = 0  # ticks with a new cell sample
        self.ticks_without_cell = 0
        self.cell_seq_seen = 0
        self.last_cell_ns = -(1 << 62)
        self.drive_status_seen = 0
        self.last_drive_ns: int | None = None  # when a new DynoStatus was last drained (None: never)
        # frame trigger: the torque cell is the loop's clock, so the drive status's age counts ticks of this many
        # seconds (lockstep over a slow transport stretches ten ticks in wall time, not in the cell's time)
        self.drive_age_tick_s: float | None = None
        self._ticks_since_drive = 0
        if push_frame is None:
            self.handler = rx
        else:
            def handler(msg, _rx=rx, _pf=push_frame):  # noqa: ANN001 - the raw log sees every received frame
                _pf(msg, True)
                _rx(msg)

            self.handler = handler

    def _error(self, e: BaseException) -> None:
        self.errors += 1
        self.last_error = f"{type(e).__name__}: {e}"

    def read(self, now: int, r: Reading) -> Reading:
        """The bus into `r` for the tick that started at `now` [ns]: everything the bus says this tick."""
        rx = self.rx
        bus_ok = True
        try:
            drain(self.bus, self.handler, self.drain_max_frames, stats=self.drain_stats)
        except BUS_ERRORS as e:
            bus_ok = False
            self._error(e)
        self.drain_ok = bus_ok
        if rx.cell_seq != self.cell_seq_seen:
            self.cell_seq_seen = rx.cell_seq
            r.w, r.t_meas = rx.cell
            self.last_cell_ns = now
            self.cells += 1
            r.cell_new = True
        else:
            self.ticks_without_cell += 1
            r.cell_new = False
        r.sensor_age_s = (now - self.last_cell_ns) * 1e-9
        if rx.dyno_status_seq != self.drive_status_seen:
            self.drive_status_seen = rx.dyno_status_seq
            self.last_drive_ns = now
            self._ticks_since_drive = 0
        elif self.last_drive_ns is not None:
            self._ticks_since_drive += 1
        if self.last_drive_ns is None:
            r.drive_age_s = _INF
        elif self.drive_age_tick_s is None:
            r.drive_age_s = (now - self.last_drive_ns) * 1e-9
        else:
            r.drive_age_s = self._ticks_since_drive * self.drive_age_tick_s
        ds = rx.dyno_status
        r.dp = ds.dp_pa if ds is not None else self.dp_nominal_pa
        r.dyno_fault_bits = ds.fault_bits if ds is not None else 0
        e2e_total = 0
        for chk in self.codec.checkers.values():
            st_ = chk.stats
            e2e_total += st_.bad_crc + st_.repeated_counter + st_.second_sender + st_.bad_dlc
        r.e2e_errors_total = e2e_total
        r.bus_ok = bus_ok and not self.error_this_tick
        self.error_this_tick = False
        r.foreign_commands = rx.dyno_command_seq  # we never receive our own: any is a second controller
        cr = rx.control_request
        r.enable = bool(cr.enable) if cr is not None else False
        r.enable_seq = rx.control_request_seq  # the enable expires unless refreshed (enable_timeout_ms)
        r.reset = rx.take_reset()
        r.cell_status_bad = rx.cell_status_bad
        r.cell_status_bits = rx.cell_status_bits
        r.cell_step_bad = rx.cell_step_bad
        r.cell_sequence_bad = rx.cell_sequence_errors()
        r.control_refused = rx.control_refused  # authentication / freshness refusals: events only
        return r

    def send(self, msg: can.Message) -> bool:
        try:
            self.bus.send(msg)
        except BUS_ERRORS as e:
            self._error(e)
            return False
        if self.push_frame is not None:
            self.push_frame(msg, False)
        return True

    def write_command(self, u: float, running: bool) -> tuple[can.Message, bool]:
        """DynoCommand: (the frame, whether it went out). A failed send marks the next Reading's bus not ok."""
        cmd = self.codec.encode_dyno_command(u, running)
        ok = self.send(cmd)
        if not ok:
            self.error_this_tick = True
        return cmd, ok

    def write_status(self, w_v: float, t_veh_hat: float, state: int, fault: int) -> bool:
        return self.send(self.codec.encode_controller_status(w_v, t_veh_hat, state, fault))

    def recv_into_state(self, timeout_s: float) -> None:
        """Frame trigger: block up to timeout_s for one frame into the receive state (an error is counted, marks
        the tick's bus not ok and is raised again: the caller decides how long to back off)."""
        try:
            msg = self.bus.recv(timeout_s)
        except BUS_ERRORS as e:
            self._error(e)
            self.error_this_tick = True
            raise
        if msg is not None:
            self.handler(msg)
