"""The plant emulator's own configuration (its truth, its own file: config/plant/*.yaml)."""

from __future__ import annotations



from pydantic import Field, model_validator

from vvdyno_rt.config.fields import I, Name, Q, Sign, StrictModel
from vvdyno_rt.config.models import VehicleConfig

# --------------------------------------------------------------------------------------------------
# Plant (emulator truth)
# --------------------------------------------------------------------------------------------------
class PlantShaft(StrictModel):
    j_dyno_kgm2: Q(ge=1e-5, le=1e4) = 0.2436
    j_trans_kgm2: Q(ge=1e-5, le=1e4) = 0.0064
    damping_nms_per_rad: Q(ge=0, le=1e3) = 0.0667
    # torsionally compliant shaft (off: None = rigid, eq. 1): J_trans and J_dyno joined by a spring and a damper
    # whose two-mass mode rings at this frequency [Hz]; the torque cell measures the shaft torque between them
    resonance_hz: Q(ge=5, le=50) | None = None
    resonance_damping_ratio: Q(ge=0, le=0.7) = 0.02  # of that mode (only with resonance_hz)

    @property
    def j_shaft_kgm2(self) -> float:
        return self.j_dyno_kgm2 + self.j_trans_kgm2


class PlantActuator(StrictModel):
    swash_time_constant_s: Q(ge=1e-4, le=10) = 0.18
    displacement_max_cc_per_rev: Q(ge=0.1, le=10_000) = 63.34
    efficiency_pumping: Q(ge=0.05, le=1) = 0.83  # dyno absorbing (T_dyno * w < 0)
    efficiency_motoring: Q(ge=0.05, le=1) = 0.77  # dyno driving
    u_min: Q(ge=-1, le=1) = -1.0
    u_max: Q(ge=-1, le=1) = 1.0
    command_timeout_ms: Q(ge=0.1, le=10_000) = 10.0  # no DynoCommand for this long -> U = 0 (the drive's own watchdog)
    # swashplate slew-rate limit |dD/dt| <= this [1/s, full displacement = 1] on the actual displacement (off: None)
    slew_rate_max_per_s: Q(ge=0.01, le=1e4) | None = None


class PlantPressure(StrictModel):
    nominal_psi: Q(ge=10, le=10_000) = 2100.0
    min_psi: Q(ge=10, le=10_000) = 2000.0
    max_psi: Q(ge=10, le=10_000) = 2200.0
    hpu_time_constant_s: Q(ge=1e-3, le=1e4) = 2.0  # the power unit pulls dP back to nominal
    accumulator_psi_per_kj: Q(ge=0, le=1e4) = 5.0  # dP rises with energy absorbed (charging), falls motoring
    # the dP the drive reports (DynoStatus; the controller's pressure compensation): sampled at this rate and held
    # between samples (off: None = the exact dP every step), with its own Gaussian noise (0: none)
    sensor_rate_hz: Q(ge=1, le=20_000) | None = None
    sensor_noise_std_psi: Q(ge=0, le=500) = 0.0

    @model_validator(mode="after")
    def _band(self) -> PlantPressure:
        if not (self.min_psi <= self.nominal_psi <= self.max_psi):
            raise ValueError("need min_psi <= nominal_psi <= max_psi")
        return self


class PlantTorqueCell(StrictModel):
    noise_std_nm: Q(ge=0, le=1e3) = 0.3
    resolution_nm: Q(ge=0, le=1e3) = 0.05
    speed_resolution_rpm: Q(ge=0, le=1e3) = 0.1
    delay_samples: I(ge=0, le=100) = 1
    sign: Sign = 1
    offset_nm: Q(ge=-1e4, le=1e4) = 0.0


class PlantPowertrain(StrictModel):
    time_constant_s: Q(ge=1e-7, le=100) = 0.1  # verify response: a near-ideal step (1e-6 s)
    torque_limit_nm: Q(ge=0.1, le=1e5) = 95.0


class PlantDriver(StrictModel):
    """PI virtual driver on the (scaled) cycle speed, as in the paper's Fig. 7."""

    cycle: Name = "udds"
    speed_scale: Q(gt=0, le=2) = 0.65
    min_speed_mps: Q(ge=0, le=50) = 1.0
    kp_n_per_mps: Q(ge=0, le=1e7) = 3000.0  # force per speed error
    ki_n_per_m: Q(ge=0, le=1e7) = 600.0
    preview_s: Q(ge=0, le=60) = 0.3  # the driver looks this far ahead on the trace


class PlantFaults(StrictModel):
    """Fault injection into the emulated rig (offline tests and drills); all off by default."""

    # the torque cell falls silent at this plant time [s] (for cell_silent_for_s): the supervisor's stale-sensor path
    cell_silent_from_s: Q(ge=0, le=1e7) | None = None
    cell_silent_for_s: Q(gt=0, le=1e7) = 1e7
    # the drive's status (DynoStatus) falls silent at this plant time [s] (for drive_status_silent_for_s): the
    # supervisor's DRIVE_STALE path (the emulator and the offline sim)
    drive_status_silent_from_s: Q(ge=0, le=1e7) | None = None
    drive_status_silent_for_s: Q(gt=0, le=1e7) = 1e7
    # the drive reports these DS_FaultBits from this plant time [s] (e.g. 32: emergency stop, flags.DYNO_FAULT_BITS)
    drive_fault_bits: I(ge=0, le=255) = 0
    drive_fault_from_s: Q(ge=0, le=1e7) | None = None
    drive_fault_for_s: Q(gt=0, le=1e7) = 1e7  # ... for this long (a released E-stop clears its bit)
    # the torque cell reports these status bits (our TC_Status layout, written into the cell profile's bits by
    # meaning: 8 = cell fault) from this plant time [s] for cell_status_for_s (emulator only)
    cell_status_bits: I(ge=0, le=15) = 0
    cell_status_from_s: Q(ge=0, le=1e7) | None = None
    cell_status_for_s: Q(gt=0, le=1e7) = 1e7


class PlantConfig(StrictModel):
    """The emulator's truth model (its own YAML)."""

    shaft: PlantShaft = Field(default_factory=PlantShaft)
    actuator: PlantActuator = Field(default_factory=PlantActuator)
    pressure: PlantPressure = Field(default_factory=PlantPressure)
    torque_cell: PlantTorqueCell = Field(default_factory=PlantTorqueCell)
    powertrain: PlantPowertrain = Field(default_factory=PlantPowertrain)
    driver: PlantDriver = Field(default_factory=PlantDriver)
    vehicle: VehicleConfig | None = None  # the road the emulator compares against; None: the controller's
    seed: I(ge=0, le=2**63 - 1) = 1
    faults: PlantFaults = Field(default_factory=PlantFaults)
