# Device profile: a commercial-style torque flange (flange-t40.dbc beside this file; its own IDs 0x1A0 / 0x1A1,
# speed and torque in separate 1 ms frames, no E2E and no counter, torque in kN.m, mounted so that its positive
# direction is the opposite of ours). Layer it over a rig config:
#   vvdyno-rt run -c config/paper-rig.yaml -c config/devices/flange-t40.yaml
# A relative `dbc:` in a config file is relative to that file. Without E2E a frozen or repeated frame cannot be
# told from a new one: `vvdyno-rt check` warns.
can:
  signals:
    e2e: false  # no E2E, no counter on either frame
    speed: {dbc: flange-t40.dbc, message: FL_Speed, signal: FL_SpeedValue, unit: rpm, sign: -1}
    torque: {dbc: flange-t40.dbc, message: FL_Torque, signal: FL_TorqueValue, unit: kN_m, sign: -1}
    status:
      # each condition by meaning (speed invalid, torque invalid, overload, cell fault): a frame that has one
      # set is not used, and the supervisor's cell plausibility rule faults CELL_IMPLAUSIBLE
      bits:
        - {signal: FL_SpeedValid, means: speed invalid, active_low: true}
        - {signal: FL_TorqueValid, means: torque invalid, active_low: true}
        - {signal: FL_Overload, means: overload}
        - {signal: FL_Status, bit: 0, means: cell fault}   # amplifier fault
        - {signal: FL_Status, bit: 1, means: cell fault}   # rotor supply fault
