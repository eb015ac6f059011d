"""The per-tick sample flags and the supervisor's states and faults: defined once, dependency-free, for the
controller, the tick, the run database readers (metrics, report, export) and the tests.

Flags of a sample (rundb ``samples.flags``): bits 0-5 are the controller's, bits 8-10 the loop's.
"""

from __future__ import annotations

from enum import IntEnum

# the controller's (control/core.py)
FLAG_SAT_HIGH = 1  # U clamped at u_max
FLAG_SAT_LOW = 2  # U clamped at u_min
FLAG_RATE_LIMITED = 4  # U rate-limited (limits.u_rate_per_s)
FLAG_NONFINITE = 8  # a non-finite input or result: the safe U went out
FLAG_RECOVERING = 16  # the feedback is handed back a speed error built up during saturation (recovery)
FLAG_RESONANCE_FALLBACK = 32  # the resonance guard has tripped: the feedforward runs on its fast path (control/ringing.py)
SATURATED = FLAG_SAT_HIGH | FLAG_SAT_LOW  # "U at a limit" (metrics' saturation fraction, the supervisor's hold)
# the loop's (tick.py)
FLAG_NO_NEW_CELL = 1 << 8  # this tick ran on a held (not new) torque-cell sample
FLAG_OVERRUN = 1 << 9  # the schedule skipped deadlines before this tick (or the tick was late before its send)
FLAG_BUS_ERROR = 1 << 10  # send or receive raised this tick

FLAG_NAMES: dict[int, str] = {
    FLAG_SAT_HIGH: "saturated high",
    FLAG_SAT_LOW: "saturated low",
    FLAG_RATE_LIMITED: "rate limited",
    FLAG_NONFINITE: "non-finite input",
    FLAG_RECOVERING: "saturation recovery",
    FLAG_RESONANCE_FALLBACK: "resonance fallback",
    FLAG_NO_NEW_CELL: "no new torque-cell sample",
    FLAG_OVERRUN: "overrun / late",
    FLAG_BUS_ERROR: "bus error",
}


def describe_flags() -> str:
    """One line for file headers (export): every bit with its meaning."""
    return "flags bits: " + ", ".join(f"{b} {n}" for b, n in FLAG_NAMES.items())


def flag_names(flags: int) -> list[str]:
    return [n for b, n in FLAG_NAMES.items() if flags & b]


class State(IntEnum):
    WAIT_SENSORS = 0
    READY = 1
    RUNNING = 2
    FAULT = 3
    STOPPING = 4


class Fault(IntEnum):
    NONE = 0
    STALE_SENSOR = 1
    E2E = 2
    OVERSPEED = 3
    TORQUE_RANGE = 4
    NONFINITE = 5
    SATURATION = 6
    BUS = 7
    OVERRUN = 8
    DYNO_FAULT = 9
    SECOND_CONTROLLER = 10  # another node sends DynoCommand on our bus
    TELEMETRY = 11  # the logger process died, or the run database could not be written (disk full, I/O error)
    CELL_IMPLAUSIBLE = 12  # torque-cell status bits, a step no shaft can make, repeated or back-in-time frames
    TARE = 13  # the torque cell's zero at rest is further than tare_max_offset_nm from the configured offset
    OSCILLATION = 14  # the cell's torque above oscillation_above_hz rings beyond oscillation_limit_nm RMS (a shaft mode)
    DRIVE_STALE = 15  # the drive's status (DynoStatus) older than its limit: the drive went silent


#: the meaning of DynoStatus DS_FaultBits (dbc/vvdyno.dbc): the DYNO_FAULT event names the bits that are set
DYNO_FAULT_BITS: dict[int, str] = {
    1 << 0: "overpressure",
    1 << 1: "oil overtemperature",
    1 << 2: "drive fault",
    1 << 3: "command timeout",
    1 << 4: "not ready",
    1 << 5: "emergency stop",
    1 << 6: "command conflict",
    1 << 7: "interlock open",
}

#: the meaning of TorqueCell TC_Status (dbc/vvdyno.dbc): a cell frame with any of them set is not used
CELL_STATUS_BITS: dict[int, str] = {
    1 << 0: "speed invalid",
    1 << 1: "torque invalid",
    1 << 2: "overload",
    1 << 3: "cell fault",
}


def dyno_fault_names(bits: int) -> list[str]:
    """The names of the DynoStatus fault bits set in `bits`, lowest bit first."""
    return [n for b, n in DYNO_FAULT_BITS.items() if bits & b]
