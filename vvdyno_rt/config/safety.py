"""The supervisor's limits and their protective bounds: SAFE_LIMITS, what unsafe_acknowledge may name, and
the checks that refuse a weakened protection unless it is acknowledged."""

from __future__ import annotations


from collections.abc import Iterable
from typing import Annotated, Literal

from pydantic import Field, ValidationInfo, model_validator

from vvdyno_rt.config.fields import I, Q, StrictBool, StrictModel
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from vvdyno_rt.config.models import Config

#: protective bounds of the supervisor limits: (field, unit, lower, upper). A value outside (a limit so loose
#: it no longer protects) is refused unless the field is listed in supervisor.unsafe_acknowledge.
SAFE_LIMITS: dict[str, tuple[str, float | None, float | None]] = {
    "stale_ms": ("ms", None, 1000.0),
    "drive_stale_ms": ("ms", None, 1000.0),
    "overspeed_rpm": ("rpm", None, 12_000.0),
    "torque_limit_nm": ("N m", None, 10_000.0),
    "saturation_hold_s": ("s", None, 60.0),
    "saturation_duty_max": ("", None, 0.95),
    "max_consecutive_overruns": ("periods", None, 1000),
    "max_stall_periods": ("periods", None, 1000),
    "e2e_error_limit": ("errors", None, 1000),
    "e2e_window_s": ("s", 0.001, 60.0),
    "safe_ramp_per_s": ("U/s", 0.5, None),
    "cell_implausible_limit": ("frames", None, 1000),
    "cell_implausible_window_s": ("s", 0.001, 60.0),
    "cell_torque_slew_nm_per_ms": ("N m/ms", None, 1000.0),
    "cell_torque_margin_nm": ("N m", None, 200.0),
    "cell_accel_factor": ("", None, 20.0),
    "cell_speed_margin_rpm": ("rpm", None, 1000.0),
    "enable_timeout_ms": ("ms", None, 5000.0),
    "reset_max_speed_rpm": ("rpm", None, 500.0),
    "oscillation_limit_nm": ("N m", None, 200.0),
    "oscillation_window_s": ("s", None, 1.0),
    "oscillation_hold_s": ("s", None, 5.0),
}
#: what supervisor.unsafe_acknowledge may name: the limits above, plus "e2e" (can.e2e: false, or one of our
#: own messages in can.e2e_exempt), "e2e_error_rate" (e2e_error_limit / e2e_window_s above the loop rate) and
#: "control_auth" (can.control_auth: false, unauthenticated ControlRequests accepted)
UNSAFE_KEYS = (*SAFE_LIMITS, "e2e", "e2e_error_rate", "control_auth")
UnsafeKey = Literal[UNSAFE_KEYS]  # pydantic checks the names; the tuple above is their one list


class SupervisorConfig(StrictModel):
    """Safety limits. Each has a hard range (the Field) and a protective bound (SAFE_LIMITS): a limit beyond
    its protective bound, like switching off E2E, is refused unless acknowledged in ``unsafe_acknowledge``."""

    stale_ms: Q(ge=0.1, le=1e6) = 5.0
    # the drive's status (DynoStatus: its pressure, fault and E-stop bits) older than this outside WAIT_SENSORS:
    # fault DRIVE_STALE. null: derived from the DBC's cycle time of DynoStatus (GenMsgCycleTime, 10 ms):
    # DRIVE_STALE_CYCLES (3) cycles, and never less than stale_ms plus one cycle (docs/supervisor.md#faults)
    drive_stale_ms: Q(ge=0.1, le=1e6) | None = None
    overspeed_rpm: Q(ge=1, le=1e6) = 6000.0
    torque_limit_nm: Q(ge=0.1, le=1e7) = 1400.0
    saturation_hold_s: Q(ge=1e-3, le=1e6) = 2.0
    # ... or saturated on more than this share of the ticks, averaged (exponentially) over saturation_hold_s: a
    # limit cycle saturating in short bursts (measured: 85-89 % of the ticks through a 12 Hz shaft with the
    # paper-literal config; at most 10 % in any 2 s of a default UDDS). Continuous saturation reaches 0.75 at
    # 1.39 x the hold, after the hold rule.
    saturation_duty_max: Q(gt=0, le=1) = 0.75
    max_consecutive_overruns: I(ge=1, le=10**9) = 20
    # one loop stall of this many periods while RUNNING (50 ms at 1 kHz; the drive's own timeout is 10 ms): fault
    max_stall_periods: I(ge=1, le=10**9) = 50
    # a loop gap (late wake-up, skipped periods, SIGSTOP) of this many periods while RUNNING: the first command
    # after it is the safe one (READY for that tick), then the controller restarts bumplessly from the shaft
    gap_safe_periods: I(ge=1, le=100) = 3
    e2e_error_limit: I(ge=1, le=10**9) = 10  # E2E errors within e2e_window_s -> fault
    e2e_window_s: Q(ge=1e-6, le=1e6) = 0.1
    safe_ramp_per_s: Q(ge=1e-6, le=1e6) | None = None  # None: step to safe U at once
    autostart: StrictBool = False
    # torque-cell plausibility (fault CELL_IMPLAUSIBLE). A cell frame is not used when its TC_Status has a bit
    # set, or when speed or torque moved further from the last used sample than a shaft can: |dT| >
    # cell_torque_slew_nm_per_ms * dt_ms + cell_torque_margin_nm (the default admits the verify response
    # procedure's near-ideal steps, ~50-100 N*m in one period, refuses a ~150 N*m one), |dw| > cell_accel_factor
    # * (torque_limit_nm + rig K) / J_shaft * dt + cell_speed_margin_rpm. Status frames, step frames and cell
    # frames the counter check rejected (replayed, conflicting counters) each fill a leaky bucket of
    # cell_implausible_limit within cell_implausible_window_s -> fault (reason status / step / sequence).
    cell_implausible_limit: I(ge=1, le=10**9) = 5
    cell_implausible_window_s: Q(ge=1e-6, le=1e6) = 1.0
    cell_torque_slew_nm_per_ms: Q(ge=1e-3, le=1e7) = 120.0
    cell_torque_margin_nm: Q(ge=0, le=1e7) = 5.0
    cell_accel_factor: Q(ge=1, le=1e6) = 2.0
    cell_speed_margin_rpm: Q(ge=0, le=1e6) = 1.0
    # RUNNING needs an authenticated enable refreshed at least this often (ControlRequest), else READY
    enable_timeout_ms: Q(ge=1, le=1e6) = 500.0
    # a FAULT reset is accepted only with the fault's cause gone and the shaft slower than this
    reset_max_speed_rpm: Q(ge=0, le=1e6) = 50.0
    # ... and, for faults without a measured cause (second controller, overrun), none seen for this long
    reset_quiet_ms: Q(ge=0, le=60_000) = 100.0
    # Tare (docs/supervisor.md#tare): at the first READY, with the shaft at rest (|w| <= tare_rest_rpm on every sample) and the
    # dyno at the safe U, the torque cell is averaged over tare_window_s before RUNNING may start; that zero
    # replaces controller.sensors.torque_offset_nm (event "tare", run meta tare_json). A zero further than
    # tare_max_offset_nm from the configured offset is fault TARE; a moving shaft skips the tare (event
    # "tare_skipped", the configured offset stays). tare: false keeps the configured offset, no wait.
    tare: StrictBool = True
    tare_window_s: Q(ge=0.01, le=60) = 1.0
    tare_rest_rpm: Q(ge=0.01, le=1000) = 2.0
    tare_max_offset_nm: Q(ge=0, le=1e4) = 5.0
    # Shaft oscillation (fault OSCILLATION): while RUNNING, the cell's torque through a 2nd-order high-pass at
    # oscillation_above_hz (clipped at 3x the limit), its RMS over oscillation_window_s (an exponential average),
    # above oscillation_limit_nm for longer than oscillation_hold_s without a break. A driveline mode our loop rings
    # up (a compliant shaft the controller does not damp: config/noise-aware.yaml on a 16 Hz shaft rings at 8 N*m
    # RMS without saturating, so no other fault catches it) drives the dyno to the safe command; a torque step (a
    # tip-in, an e-motor's 100 N*m in 10 ms) rings the high-pass for ~0.1 s and is not a fault. Normal driving
    # (paper rig, four cycles, three controllers) holds at most ~1 N*m for 0.5 s (the cell's noise alone 0.3): set
    # the limit above your powertrain's own sustained torque ripple (engine firing pulses pass a transmission),
    # which `sim`/`demo` report as cell_oscillation_max_nm. null: off (acknowledge oscillation_limit_nm).
    oscillation_limit_nm: Q(gt=0, le=1e6) | None = 4.0
    oscillation_above_hz: Q(ge=0.5, le=200) = 5.0
    oscillation_window_s: Q(ge=0.005, le=1e3) = 0.05
    oscillation_hold_s: Q(ge=0.0, le=1e3) = 0.5
    #: Protections knowingly weakened, e.g. ``[e2e, stale_ms]``: needed for ``can.e2e: false`` (or exempting
    #: one of our own messages from E2E), for a supervisor limit beyond its protective bound (SAFE_LIMITS:
    #: stale_ms <= 1000 ms, drive_stale_ms <= 1000 ms, overspeed_rpm <= 12000, torque_limit_nm <= 10000, saturation_hold_s <= 60,
    #: saturation_duty_max <= 0.95,
    #: max_consecutive_overruns / max_stall_periods / e2e_error_limit <= 1000, 0.001 <= e2e_window_s <= 60,
    #: safe_ramp_per_s >= 0.5, cell_implausible_limit <= 1000, 0.001 <= cell_implausible_window_s <= 60,
    #: cell_torque_slew_nm_per_ms <= 1000, cell_torque_margin_nm <= 200, cell_accel_factor <= 20,
    #: cell_speed_margin_rpm <= 1000, enable_timeout_ms <= 5000, reset_max_speed_rpm <= 500,
    #: oscillation_limit_nm <= 200 and not null, oscillation_window_s <= 1, oscillation_hold_s <= 5),
    #: ``e2e_error_rate``
    #: for e2e_error_limit / e2e_window_s above the loop rate and ``control_auth`` for can.control_auth: false.
    #: `vvdyno-rt check` prints a WARNING for each acknowledged setting (see unsafe_settings()).
    unsafe_acknowledge: Annotated[list[UnsafeKey], Field(max_length=len(UNSAFE_KEYS))] = Field(default_factory=list)

    @model_validator(mode="after")
    def _protective(self, info: ValidationInfo) -> SupervisorConfig:
        if not defer_safety(info):
            raise_unsafe([(p, m) for p, m in supervisor_violations(self, "supervisor.")])
        return self


def defer_safety(info: ValidationInfo | None) -> bool:
    ctx = getattr(info, "context", None) if info is not None else None
    return bool(ctx and ctx.get("defer_safety"))


def raise_unsafe(violations: list[tuple[str, str]]) -> None:
    if violations:
        raise ValueError("; ".join(f"{p}: {m}" for p, m in violations))


def bound_text(unit: str, lo: float | None, hi: float | None) -> str:
    if lo is not None and hi is not None:
        return f"expected {lo:g} ≤ value ≤ {hi:g} {unit}"
    return f"expected ≥ {lo:g} {unit}" if lo is not None else f"expected ≤ {hi:g} {unit}"


def supervisor_violations(s: SupervisorConfig, prefix: str, ack: Iterable[str] | None = None) -> list[tuple[str, str]]:
    """(dotted path, message) for every limit beyond its protective bound that is not acknowledged."""
    ack = set(s.unsafe_acknowledge if ack is None else ack)
    out = []
    for name, (unit, lo, hi) in SAFE_LIMITS.items():
        v = getattr(s, name)
        if name == "oscillation_limit_nm" and v is None and name not in ack:
            out.append((prefix + name, "null switches the shaft-oscillation fault off; to run without it add "
                                       f"{name!r} to supervisor.unsafe_acknowledge"))
            continue
        if v is None or name in ack:
            continue
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            out.append((prefix + name, f"{v:g} no longer protects ({bound_text(unit, lo, hi)}); to run with it "
                                       f"anyway add {name!r} to supervisor.unsafe_acknowledge"))
    return out


def cross_violations(cfg: Config, acknowledged: bool = False) -> list[tuple[str, str, str]]:
    """(dotted path, ack key, message) for the protections that span sections."""
    out = []
    can_cfg = cfg.can
    if not can_cfg.e2e:
        out.append(("can.e2e", "e2e", "E2E protection is off"))
    else:
        from vvdyno_rt.bus.config import OWN_MESSAGES

        own = sorted(set(can_cfg.e2e_exempt) & set(OWN_MESSAGES))
        if own:
            out.append(("can.e2e_exempt", "e2e", f"our own messages {own} exempt from E2E"))
    if not can_cfg.control_auth:
        out.append(("can.control_auth", "control_auth", "ControlRequest authentication is off: anyone on the bus "
                    "can enable the dyno and reset faults"))
    s = cfg.supervisor
    rate = s.e2e_error_limit / s.e2e_window_s
    if rate > cfg.loop.rate_hz:
        out.append(("supervisor.e2e_error_limit", "e2e_error_rate",
                    f"{s.e2e_error_limit} errors in {s.e2e_window_s:g} s tolerates {rate:g} E2E errors/s, more than "
                    f"the loop rate (loop.rate_hz {cfg.loop.rate_hz:g}): a cell whose every frame fails never faults"))
    return out


def safety_violations(cfg: Config) -> list[tuple[str, str]]:
    """(dotted path, message) for every weakened protection that is not acknowledged (empty: all fine)."""
    ack = set(cfg.supervisor.unsafe_acknowledge)
    out = supervisor_violations(cfg.supervisor, "supervisor.")
    for path, key, msg in cross_violations(cfg):
        if key not in ack:
            out.append((path, f"{msg}; to run with it anyway add {key!r} to supervisor.unsafe_acknowledge"))
    return out


def unsafe_settings(cfg: Config) -> list[str]:
    """One line per acknowledged unsafe setting (and autostart), for `check` warnings and the daemon's log."""
    ack = set(cfg.supervisor.unsafe_acknowledge)
    out = []
    s = cfg.supervisor
    for name, (unit, lo, hi) in SAFE_LIMITS.items():
        v = getattr(s, name)
        if name in ack and v is not None and ((lo is not None and v < lo) or (hi is not None and v > hi)):
            out.append(f"supervisor.{name} = {v:g} is beyond its protective bound ({bound_text(unit, lo, hi)}), "
                       "acknowledged in supervisor.unsafe_acknowledge")
    for path, key, msg in cross_violations(cfg):
        if key in ack:
            out.append(f"{path}: {msg}, acknowledged in supervisor.unsafe_acknowledge")
    if s.autostart:
        out.append("supervisor.autostart: the daemon enters RUNNING without a ControlRequest")
    return out
