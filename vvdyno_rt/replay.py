"""Golden replay: feed a recorded raw CAN log (the daemon's BLF/ASC) through the controller and compare its
DynoCommand outputs with the recorded ones -- bit-exact with the same config, a what-if with another.

The daemon's raw log holds, in processing order, the frames each tick drained (RX, logged before they are
checked) followed by the tick's DynoCommand (TX). So the log splits into ticks at each recorded DynoCommand,
and each tick is re-run exactly as the loop ran it: the same codec checks the same frames, the controller
steps on the newest complete torque-cell pair and the newest dP. The supervisor's decisions depend on the
wall clock (staleness, overruns), which a CAN log does not carry; they are taken from the recording: a
recorded command with enable set is a RUNNING tick, and the first one after a non-RUNNING tick is the bumpless
start. So a changed config shows what the commands would have been on the same inputs and the same
supervisor decisions -- the what-if tool for retuning from a recorded test.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import can

from .bus.codec import Codec, RxState
from .config import Config, ConfigError
from .control.core import Controller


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


def read_log(path: str | Path) -> list[can.Message]:
    p = Path(path)
    if not p.exists():
        raise ConfigError(f"{p}: no such CAN log")
    try:
        with can.LogReader(str(p)) as reader:
            return list(reader)
    except Exception as e:  # noqa: BLE001 - python-can readers raise many kinds
        raise ConfigError(f"{p}: cannot read CAN log ({type(e).__name__}: {e}); expected .blf, .asc, .log, .csv, .trc") from None


def replay(cfg: Config, messages: list[can.Message]) -> ReplayResult:
    codec = Codec(cfg.can)
    out_codec = Codec(cfg.can)
    dc_msg = codec.messages["DynoCommand"]
    dc_id = dc_msg.frame_id
    u_sig = next(s for s in dc_msg.signals if s.name == "DC_U")
    rx = RxState(codec)
    ctl = Controller(cfg)
    safe_u = cfg.controller.limits.safe_u
    dp_nominal = cfg.rig.dp_nominal_pa
    w = t_meas = 0.0
    was_running = False
    ticks = compared = mismatches = running = skipped = 0
    payload_exact = True
    sum_sq = 0.0
    max_du = 0.0
    first_t = first_k = None
    t_first = None
    rx_frames = 0
    counter_synced = False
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
        enabled = bool(rec["DC_Enable"])
        if rx.cell is not None:
            w, t_meas = rx.cell
        ds = rx.dyno_status
        dp = ds.dp_pa if ds is not None else dp_nominal
        if enabled:
            if not was_running:
                ctl.reset(w, t_meas, dp)
            u = ctl.step(w, t_meas, dp)
            if not math.isfinite(u):
                u = safe_u
            running += 1
        else:
            u = safe_u
        was_running = enabled
        if not counter_synced:
            # start the replay's counter where the recording was, so whole payloads compare
            out_codec._tx_dc.counter = (rec["DC_Counter"]) % 16  # noqa: SLF001
            counter_synced = True
        mine = out_codec.encode_dyno_command(u, enabled)
        mine_raw = dc_msg.decode(mine.data, decode_choices=False, scaling=False)
        compared += 1
        du = (int(mine_raw["DC_U"]) - int(rec["DC_U"])) * u_sig.scale
        if bytes(mine.data) != bytes(m.data):
            payload_exact = False
        if int(mine_raw["DC_U"]) != int(rec["DC_U"]) or int(mine_raw["DC_Enable"]) != int(rec["DC_Enable"]):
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
