# Device profile: a drive / valve controller with its own command and status frames (valve-d6.dbc beside this
# file): the setpoint in percent of full displacement (0.01 % per bit), an enable that is 2 when on, ΔP in kPa,
# the measured displacement in percent, and its status as separate flags and an error byte -- each mapped here by
# meaning onto the supervisor's drive conditions (overpressure, oil overtemperature, drive fault, command
# timeout, not ready, emergency stop, command conflict, interlock open; any set is DYNO_FAULT naming it). No E2E
# on its frames. Layer it over a rig config:
#   vvdyno-rt run -c config/paper-rig.yaml -c config/devices/valve-d6.yaml
can:
  drive:
    e2e: false  # no E2E on either frame
    command:
      dbc: valve-d6.dbc
      message: VC_Command
      u_signal: VC_Setpoint
      u_full_scale: 100.0      # U = 1 is 100 %
      u_sign: 1
      enable_signal: VC_Enable
      enable_on: 2
      enable_off: 0
    status:
      dbc: valve-d6.dbc
      message: VC_Status
      dp_signal: VS_DeltaP
      dp_unit: kPa
      swash_signal: VS_Position
      swash_full_scale: 100.0
      bits_signal: VS_Errors
      bits:
        - {bit: 0, means: overpressure}
        - {bit: 1, means: oil overtemperature}
        - {bit: 2, means: drive fault}
        - {bit: 3, means: command timeout}
        - {signal: VS_Ready, means: not ready, active_low: true}
        - {signal: VS_EStop, means: emergency stop}
        - {signal: VS_InterlockClosed, means: interlock open, active_low: true}
