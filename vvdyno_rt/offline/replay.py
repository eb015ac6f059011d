"""Golden replay: feed a recorded raw CAN log (the daemon's BLF/ASC) through the controller and compare its
DynoCommand outputs with the recorded ones -- bit-exact with the same config, a what-if with another.

The daemon's raw log holds, in processing order, the frames each tick drained (RX, logged before they are
checked) followed by the tick's DynoCommand (TX). So the log splits into ticks at each recorded DynoCommand,
and each tick is re-run through the daemon's own tick (tick.py): the same codec checks the same frames, the
controller steps on the newest complete torque-cell pair and the newest dP. The supervisor's decisions depend
on the wall clock (staleness, overruns), which a CAN log does not carry; RecordedSupervisor takes them from the
recording -- a recorded command with enable set is a RUNNING tick -- and decides the bumpless start and the
resume with the live supervisor's own StartRule. So a changed config shows what the commands would have been
on the same inputs and the same supervisor decisions -- the what-if tool for retuning from a recorded test.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import can

from vvdyno_rt.bus.codec import Codec

from vvdyno_rt.bus.rx import RxState
from vvdyno_rt.config import Config, ConfigError
from vvdyno_rt.control.core import Controller
from vvdyno_rt.flags import State
from vvdyno_rt.runtime.supervisor import StartRule
from vvdyno_rt.runtime.tick import Reading, Tick


@dataclass
class ReplayResult:
    ticks: int
    compared: int
    bit_exact: bool
    payload_exact: bool
    mismatches: int
    max_abs_du: float
    rms_du: float
    first_divergence_s: float | None
    first_divergence_tick: int | None
    running_ticks: int
    rx_frames: int
    rx_rejected: int
    skipped_tx: int

    def as_dict(self) -> dict:
        return dict(self.__dict__)


class LogTruncated(ConfigError):
    """The CAN log is not whole (cut short, or never closed by its writer): a replay of part of a run must not
    pass as bit-exact. Bad input: the CLI exits 2."""


def check_complete(path: str | Path) -> None:
    """Raise LogTruncated when the log is visibly incomplete. BLF: the file header records the file size and
    the object count when the writer closes it (python-can's BLFWriter.stop); a file shorter than its header
    says is truncated, and a header with no count was never closed. ASC: the writer's last line is
    "End TriggerBlock". Other formats carry no such mark (the --from-run tick count still checks them)."""
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix == ".blf":
        from can.io.blf import FILE_HEADER_SIZE, BLFReader

        with BLFReader(str(p)) as r:
            declared, count = r.file_size, r.object_count
        actual = p.stat().st_size
        if count == 0 and declared <= FILE_HEADER_SIZE and actual > FILE_HEADER_SIZE:
            raise LogTruncated(f"{p}: truncated: the BLF was never closed by its writer (its header records no size "
                               f"and no object count; {actual} bytes): the recording may end anywhere")
        if actual < declared:
            raise LogTruncated(f"{p}: truncated: {actual} bytes of the {declared} its BLF header records "
                               f"({count} objects)")
    elif suffix == ".asc":
        with p.open("rb") as fh:
            fh.seek(max(0, p.stat().st_size - 256))
            tail = fh.read().decode("latin-1").strip().splitlines()
        if not tail or tail[-1].strip() != "End TriggerBlock":
            raise LogTruncated(f"{p}: truncated: the ASC does not end with its writer's \"End TriggerBlock\" line")


def read_log(path: str | Path) -> list[can.Message]:
    p = Path(path)
    if not p.exists():
        raise ConfigError(f"{p}: no such CAN log")
    if not p.is_file():
        raise ConfigError(f"{p}: not a file; expected a CAN log (.blf, .asc, ...)")
    try:
        check_complete(p)
        with can.LogReader(str(p)) as reader:
            return list(reader)
    except LogTruncated:
        raise
    except Exception as e:  # noqa: BLE001 - python-can readers raise many kinds
        raise ConfigError(f"{p}: cannot read CAN log ({type(e).__name__}: {e}); expected .blf, .asc, .log, .csv, .trc") from None


class RecordedSupervisor:
    """The supervisor's decisions as recorded: RUNNING where the recorded command had enable set, else READY
    (the safe command). started / resumed by the live supervisor's StartRule on that state sequence."""

    def __init__(self, safe_u: float, tare_offset_nm: float | None = None):
        self.safe_u = safe_u
        self.tare_offset_nm = tare_offset_nm  # the run's tared cell zero (its "tare" event), applied at the start
        self.state = State.READY
        self.started = self.resumed = False
        self.enabled = False  # the recorded command of the tick being replayed
        self._rule = StartRule()
        self._rule.h1 = State.READY

    def step(self, now: float, r: Reading) -> State:
        rule = self._rule
        rule.begin(self.state)
        self.state = State.RUNNING if self.enabled else State.READY
        rule.end(self.state)
        self.started, self.resumed = rule.started, rule.resumed
        return self.state

    def late(self, now: float, late_ms: float) -> None:  # the recording already holds the decision
        return None

    def command(self, u_controller: float) -> float:
        if self.state == State.RUNNING and math.isfinite(u_controller):
            return u_controller
        return self.safe_u


def replay(cfg: Config, messages: list[can.Message], tare_offset_nm: float | None = None) -> ReplayResult:
    codec = Codec(cfg.can)
    out_codec = Codec(cfg.can)
    dc_msg = codec.drive_command_message  # DynoCommand, or the drive profile's command (can.drive)
    dc_id = dc_msg.frame_id
    dmap = cfg.can.drive.command
    u_name, en_name = dmap.u_signal, dmap.enable_signal
    u_sig = next(s for s in dc_msg.signals if s.name == u_name)
    counter_name = next((s.name for s in dc_msg.signals if s.name.endswith("_Counter")), None)
    rx = RxState(codec)
    safe_u = cfg.controller.limits.safe_u
    sup = RecordedSupervisor(safe_u, tare_offset_nm)
    core = Tick(Controller.from_config(cfg), sup, safe_u)
    r = Reading()
    dp_nominal = cfg.rig.dp_nominal_pa
    ticks = compared = mismatches = running = skipped = 0
    payload_exact = True
    sum_sq = 0.0
    max_du = 0.0
    first_t = first_k = None
    t_first = None
    rx_frames = 0
    counter_synced = False
    cell_seq_seen = 0  # (RxState's before any cell frame; the daemon starts there too)
    for m in messages:
        if t_first is None:
            t_first = m.timestamp
        if m.is_rx:
            rx_frames += 1
            rx(m)
            continue
        if m.arbitration_id != dc_id or m.is_error_frame:
            skipped += 1  # ControllerStatus and other TX frames carry no tick
            continue
        # one tick: the frames before this command were what the loop drained
        ticks += 1
        rec = dc_msg.decode(m.data, decode_choices=False, scaling=False)
        enabled = rec[en_name] == dmap.enable_on if en_name is not None else True
        if rx.cell is not None:
            r.w, r.t_meas = rx.cell
        # a new cell pair since the last tick, or the held one (as the daemon decides it: the interval speed
        # estimator predicts through a held sample)
        r.cell_new = rx.cell_seq != cell_seq_seen
        cell_seq_seen = rx.cell_seq
        ds = rx.dyno_status
        r.dp = ds.dp_pa if ds is not None else dp_nominal
        sup.enabled = enabled
        u = core.update(float(ticks), r)
        if core.running:
            running += 1
        if not counter_synced and counter_name is not None:
            # start the replay's counter where the recording was, so whole payloads compare
            out_codec._tx_dc.counter = int(rec[counter_name]) % 16  # noqa: SLF001
            counter_synced = True
        mine = out_codec.encode_dyno_command(u, enabled)
        mine_raw = dc_msg.decode(mine.data, decode_choices=False, scaling=False)
        compared += 1
        du = (int(mine_raw[u_name]) - int(rec[u_name])) * u_sig.scale / (dmap.u_full_scale)
        if bytes(mine.data) != bytes(m.data):
            payload_exact = False
        if int(mine_raw[u_name]) != int(rec[u_name]) or (en_name is not None
                                                           and int(mine_raw[en_name]) != int(rec[en_name])):
            mismatches += 1
            if first_k is None:
                first_k = ticks - 1
                first_t = m.timestamp - (t_first or m.timestamp)
        sum_sq += du * du
        max_du = max(max_du, abs(du))
    return ReplayResult(
        ticks=ticks, compared=compared, bit_exact=mismatches == 0 and compared > 0, payload_exact=payload_exact and compared > 0,
        mismatches=mismatches, max_abs_du=max_du, rms_du=math.sqrt(sum_sq / compared) if compared else 0.0,
        first_divergence_s=first_t, first_divergence_tick=first_k, running_ticks=running, rx_frames=rx_frames,
        rx_rejected=codec.rx_stats().rejected, skipped_tx=skipped,
    )
