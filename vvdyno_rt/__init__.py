"""vvdyno-rt: virtual-vehicle control of a low-inertia hydrostatic dynamometer.

The folders are the architecture (one line per module: docs/layout.md): control/ the pure control core, runtime/
the tick, the supervisor and the daemon, bus/ CAN, plant/ the emulator, procedures/ verify, identify and
commission, offline/ sim and replay, reports/ what a run database becomes, telemetry/ the logger and the run
database, config/ the configuration, cli/ one module per command.
"""

__version__ = "0.1.0"
