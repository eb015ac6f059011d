"""The plant emulator as its own process on the bus: it stands in for the dyno drive and the torque cell.

It steps the truth model (vvdyno_rt.plant) once per period (realtime: a wake-up late by whole periods steps
those too, with the newest command -- the physics does not wait for this process; up to CATCH_UP_MAX_STEPS at
once, beyond that the plant stands still and the steps are counted as frozen), publishes TorqueCell every period and
DynoStatus at its DBC cycle time (10 ms: every 10th period at 1 kHz, every period at 100 Hz), and applies the newest valid DynoCommand -- with the drive's own watchdog: no valid
DynoCommand for `command_timeout_ms`, or enable off, and the swashplate command drops to U = 0.

Modes
  realtime  fixed-rate loop on absolute deadlines (the plant's own clock)
  lockstep  the plant advances one period per DynoCommand it receives (deterministic on slow machines;
            the daemon runs with the frame trigger); without commands it still advances, at U = 0, every
            `lockstep_timeout_s`, so a dead controller shows as a dyno at rest, not a frozen one.
Command conflict: as a real drive's safety would, the drive latches off when it sees DynoCommand from two
senders (its E2E checker counts a second sender: interleaved counters, one counter with two contents, excess
rate; LATCH_CONFLICTS of them within 0.25 s -- a restarted controller's new counter collides once or twice): U = 0 whatever the commands say, DynoStatus fault bit 6 (DS_FAULT_COMMAND_CONFLICT) set. The latch
clears only when no conflict was seen for `latch_clear_s` (1 s) and the newest command is a valid enable-off
one (the controller, itself in FAULT, commands enable off; a reset needs enable low, as on a real drive).
With `hold`, the plant stands still (publishing) until the first enabled DynoCommand (verification over the
bus: the procedure's time 0 is where the controller takes over). A `t_veh_profile` replaces the driver.
Truth (w, T_veh, T_dyno, cycle speed, applied U) is kept per step and written every `flush_every_s` (small
batches: a large one stalls the loop) and at the end to a small SQLite file for the demo and the tests to merge with the daemon's run database.
"""

from __future__ import annotations

import time
from pathlib import Path

import can

from vvdyno_rt.bus.codec import Codec

from vvdyno_rt.bus.rx import DrainStats, RxState, drain
from vvdyno_rt.config import Config, PlantConfig
from vvdyno_rt.cycles import Cycle, load_cycle
from vvdyno_rt.plant.model import Plant
from vvdyno_rt.runtime.clock import PeriodicSchedule
from vvdyno_rt.telemetry.rundb import TruthWriter

CATCH_UP_MAX_STEPS = 1000  # a stall of the emulator up to 1 s is stepped through on waking (~10 ms of CPU)

DS_FAULT_ESTOP = 1 << 5  # DynoStatus DS_FaultBits bit5: emergency stop (flags.DYNO_FAULT_BITS)
DS_FAULT_COMMAND_CONFLICT = 1 << 6  # DynoStatus DS_FaultBits bit6: latched off on a second DynoCommand sender
LATCH_CONFLICTS = 3  # counter conflicts (second sender) ...
LATCH_WINDOW_NS = 250_000_000  # ... within 0.25 s latch the drive; one or two are a controller's restart



class Emulator:
    def __init__(
        self,
        cfg: Config,
        plant_cfg: PlantConfig,
        bus: can.BusABC,
        codec: Codec,
        *,
        mode: str = "realtime",
        cycle: Cycle | None = None,
        truth_path: str | Path | None = None,
        lockstep_timeout_s: float = 0.05,
        flush_every_s: float = 0.1,
        t_veh_profile=None,
        hold: bool = False,
        latch_clear_s: float = 1.0,
    ):
        self.dt = cfg.loop.dt_s
        self.plant = Plant(plant_cfg, cfg.vehicle, self.dt, cycle)
        if t_veh_profile is not None:  # a verification procedure's vehicle torque instead of the driver
            from vvdyno_rt.plant.driver import ProfileDriver

            self.plant.driver = ProfileDriver(t_veh_profile, self.plant.driver)
        # hold: the plant stands still (publishing its measurements) until the first enabled DynoCommand, so a
        # procedure's time 0 is where the controller takes over, as in the offline sim
        self.hold = hold
        self.held_publishes = 0
        self.caught_up_steps = 0  # realtime: periods this process was late for, stepped on waking (the physics went on)
        self.frozen_steps = 0  # ... beyond CATCH_UP_MAX_STEPS of them at once: the plant stood still for those
        self.bus = bus
        self.codec = codec
        self.mode = mode
        self.rx = RxState(codec)
        self.drain_stats = DrainStats()
        self.timeout_ns = int(plant_cfg.actuator.command_timeout_ms * 1e6)
        self.lockstep_timeout_s = lockstep_timeout_s
        self.truth_path = Path(truth_path) if truth_path else None
        self.flush_every = max(1, int(flush_every_s / self.dt))
        self._truth: list[tuple] = []
        self._writer = TruthWriter(self.truth_path) if self.truth_path else None  # rundb owns the truth file
        self.stop_requested = False
        self.mute_cell = False  # fault injection (SIGUSR1 toggles): the torque cell goes silent
        # DynoStatus at its DBC cycle time in plant periods; plant.faults silence it or set its fault bits
        cyc = codec.drive_status_message.cycle_time
        self.status_every = max(1, round(cyc * 1e-3 / self.dt)) if cyc else 10
        self._next_status = 0  # the step count at which the next DynoStatus is due
        f = plant_cfg.faults
        ds = f.drive_status_silent_from_s
        self.drive_silent = (ds, ds + f.drive_status_silent_for_s) if ds is not None else None
        self.drive_fault = ((f.drive_fault_from_s, f.drive_fault_from_s + f.drive_fault_for_s, f.drive_fault_bits)
                            if f.drive_fault_from_s is not None else None)
        self.drive_silent_publishes = 0  # DynoStatus frames left out (faults.drive_status_silent_from_s)
        self.cell_status = ((f.cell_status_from_s, f.cell_status_from_s + f.cell_status_for_s, f.cell_status_bits)
                            if f.cell_status_from_s is not None else None)
        self.cell_mutes = 0
        self.estop = False  # fault injection (SIGUSR2 toggles): the drive's emergency stop, DS_FaultBits bit 5
        self.u_applied = 0.0
        self.commands = 0
        self.timeouts = 0  # steps run at U = 0 because commands had stopped
        self.send_errors = 0
        self.steps = 0
        self.schedule: PeriodicSchedule | None = None
        # the drive's command-conflict latch
        self._dc_stats = codec.checkers[codec.drive_command_message.name].stats
        self._conflicts_seen = 0
        self._conflict_ns = 0
        self._conflict_times: list[int] = []
        self.latch_clear_ns = int(latch_clear_s * 1e9)
        self.latched = False
        self.latches = 0  # times the drive latched off
        self.latched_steps = 0  # steps run at U = 0 because of the latch

    def request_stop(self, *_: object) -> None:
        self.stop_requested = True

    def toggle_estop(self, *_: object) -> None:
        """Fault injection (SIGUSR2 toggles): the drive's emergency stop pressed / released (DS_FaultBits bit 5)."""
        self.estop = not self.estop

    def toggle_mute(self, *_: object) -> None:
        self.mute_cell = not self.mute_cell
        self.cell_mutes += 1

    def _send(self, msg: can.Message) -> None:
        try:
            self.bus.send(msg)
        except (can.CanError, OSError, ValueError):
            self.send_errors += 1

    def _publish(self) -> None:
        w, t, dp = self.plant.measure()
        if not self.mute_cell:
            cs = self.cell_status
            status = cs[2] if cs is not None and cs[0] <= self.plant.t < cs[1] else 0
            for m in self.codec.encode_cell(w, t, status):
                self._send(m)
        k = self.steps + self.held_publishes
        if k >= self._next_status:  # also when a catch-up stepped over the multiple: a status is never skipped
            self._next_status = k - k % self.status_every + self.status_every
            t_plant = self.plant.t
            sil = self.drive_silent
            if sil is not None and sil[0] <= t_plant < sil[1]:
                self.drive_silent_publishes += 1
                return
            bits = (DS_FAULT_COMMAND_CONFLICT if self.latched else 0) | (DS_FAULT_ESTOP if self.estop else 0)
            df = self.drive_fault
            if df is not None and df[0] <= t_plant < df[1]:
                bits |= df[2]
            self._send(self.codec.encode_dyno_status(dp, self.plant.actuator.d, bits))

    def _conflict_latch(self, now_ns: int, fresh: bool) -> bool:
        """Update the command-conflict latch after receiving; True while the drive is latched off, and on a step
        that saw a conflict (that step's newest command is not trusted). `fresh`: the newest command is valid
        and within the drive's timeout."""
        n = self._dc_stats.second_sender
        if n != self._conflicts_seen:
            new = n - self._conflicts_seen
            self._conflicts_seen = n
            self._conflict_ns = now_ns
            # a controller that restarts (its counter starts anew) collides with the old sequence once or twice;
            # a second sender keeps colliding: latch on LATCH_CONFLICTS within LATCH_WINDOW_NS
            recent = [t for t in self._conflict_times if now_ns - t < LATCH_WINDOW_NS] + [now_ns] * max(new, 0)
            self._conflict_times = recent[-LATCH_CONFLICTS:]
            if not self.latched and len(recent) >= LATCH_CONFLICTS:
                self.latched = True
                self.latches += 1
            return True  # a conflict this step: the newest command is not trusted (U = 0), latched or not
        elif self.latched and fresh and now_ns - self._conflict_ns >= self.latch_clear_ns:
            cmd = self.rx.dyno_command
            if cmd is not None and not cmd.enable:
                self.latched = False
        return self.latched

    def _record(self, now_ns: int) -> None:
        p = self.plant
        self._truth.append((p.k, now_ns, p.t, p.shaft.w, p.t_veh, p.t_dyno, p.driver.v_ref, self.u_applied, p.actuator.dp,
                            p.shaft.w_dyno))
        if len(self._truth) >= self.flush_every:
            self.flush()

    def flush(self) -> None:
        if self._writer is not None and self._truth:
            self._writer.append(self._truth)
        self._truth.clear()

    def close(self) -> None:
        self.flush()
        if self._writer is not None:
            self._writer.close()

    def _newest_command(self, now_ns: int, last_cmd_ns: int) -> tuple[float, int]:
        seq0 = self.rx.dyno_command_seq
        try:
            drain(self.bus, self.rx, 64, stats=self.drain_stats)
        except (can.CanError, OSError, ValueError):
            pass
        if self.rx.dyno_command_seq != seq0:
            self.commands += self.rx.dyno_command_seq - seq0
            last_cmd_ns = now_ns
        cmd = self.rx.dyno_command
        if self._conflict_latch(now_ns, cmd is not None and now_ns - last_cmd_ns <= self.timeout_ns):
            self.latched_steps += 1
            return 0.0, last_cmd_ns
        if cmd is None or now_ns - last_cmd_ns > self.timeout_ns or not cmd.enable:
            if cmd is not None and now_ns - last_cmd_ns > self.timeout_ns:
                self.timeouts += 1
            return 0.0, last_cmd_ns
        return cmd.u, last_cmd_ns

    def run(self, duration_s: float | None = None) -> dict:
        n_max = int(round(duration_s / self.dt)) if duration_s else None
        clock = time.monotonic_ns
        last_cmd_ns = -(1 << 62)
        if self.mode == "lockstep":
            self._publish()
            while not self.stop_requested and (n_max is None or self.steps < n_max):
                seq0 = self.rx.dyno_command_seq
                deadline = time.monotonic() + self.lockstep_timeout_s
                while self.rx.dyno_command_seq == seq0 and not self.stop_requested:
                    left = deadline - time.monotonic()
                    if left <= 0:
                        break
                    try:
                        msg = self.bus.recv(left)
                    except (can.CanError, OSError, ValueError):
                        msg = None
                        time.sleep(0.001)
                    if msg is not None:
                        self.rx(msg)
                now = clock()
                if self._conflict_latch(now, self.rx.dyno_command_seq != seq0):
                    self.commands += self.rx.dyno_command_seq - seq0
                    self.latched_steps += 1
                    self.u_applied = 0.0
                elif self.rx.dyno_command_seq != seq0:
                    self.commands += self.rx.dyno_command_seq - seq0
                    cmd = self.rx.dyno_command
                    self.u_applied = cmd.u if cmd.enable else 0.0
                else:
                    self.timeouts += 1
                    self.u_applied = 0.0
                self.plant.step(self.u_applied)
                self.steps += 1
                self._record(now)
                self._publish()
        else:
            sched = self.schedule = PeriodicSchedule(int(round(self.dt * 1e9)))
            sched.start()
            while not self.stop_requested and (n_max is None or self.steps < n_max):
                sched.wait()
                now = clock()
                self.u_applied, last_cmd_ns = self._newest_command(now, last_cmd_ns)
                if self.hold:
                    cmd = self.rx.dyno_command
                    if cmd is None or not cmd.enable or now - last_cmd_ns > self.timeout_ns or self.latched:
                        self.held_publishes += 1
                        self._publish()
                        continue
                    self.hold = False
                else:
                    # the physics does not wait for this process: the periods it was late for (starved, a GC
                    # pause) are stepped now with the newest command (the drive's), the cell published once for
                    # the newest state -- a real shaft goes on turning while its torque cell's frames are late
                    missed = sched.last_skipped
                    if missed > CATCH_UP_MAX_STEPS:
                        self.frozen_steps += missed - CATCH_UP_MAX_STEPS
                        missed = CATCH_UP_MAX_STEPS
                    period = sched.period_ns
                    while missed > 0 and (n_max is None or self.steps < n_max - 1):
                        self.plant.step(self.u_applied)
                        self.steps += 1
                        self.caught_up_steps += 1
                        self._record(now - missed * period)
                        missed -= 1
                self.plant.step(self.u_applied)
                self.steps += 1
                self._record(now)
                self._publish()
        # the drive stops on its own: no torque when the emulator goes away
        self.u_applied = 0.0
        self.close()
        return {
            "steps": self.steps,
            "commands": self.commands,
            "timeout_steps": self.timeouts,
            "send_errors": self.send_errors,
            "rx": self.codec.rx_stats().as_dict(),
            "final_u": self.u_applied,
            "cell_mutes": self.cell_mutes,
            "drive_silent_publishes": self.drive_silent_publishes,
            "overruns": self.schedule.overruns if self.schedule is not None else 0,
            "w_rad_s": self.plant.shaft.w,
            "held_publishes": self.held_publishes,
            "caught_up_steps": self.caught_up_steps,
            "frozen_steps": self.frozen_steps,
            "latches": self.latches,
            "latched_steps": self.latched_steps,
            "latched": self.latched,
        }


def default_cycle(plant_cfg: PlantConfig, name: str | None = None) -> Cycle:
    d = plant_cfg.driver
    return load_cycle(name or d.cycle, d.speed_scale, d.min_speed_mps)
