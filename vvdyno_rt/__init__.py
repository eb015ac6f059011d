"""vvdyno-rt: virtual-vehicle control of a low-inertia hydrostatic dynamometer.

Layout (read -> update -> write):
  control/   pure math: observer, virtual vehicle, feedforward, feedback design, controller core
  plant/     the emulator's truth model (shaft, actuator, torque cell, driver, powertrain)
  bus/       CAN: bus factory, DBC codec, AUTOSAR E2E protection
  rt/        real-time executive: deadline clock, RT setup, the 1 kHz loop, systemd notify
  supervisor.py  the safety state machine
  telemetry/ shared-memory ring and the logger process that writes the run database
  cli/       one module per subcommand
"""

__version__ = "0.1.0"
