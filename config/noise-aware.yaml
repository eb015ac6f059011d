# Issue 11: the controller designed against the sensors' noise. Layer it on the rig:
#   vvdyno-rt sim -c config/paper-rig.yaml -c config/noise-aware.yaml
# Full UDDS x 0.65, seed 1 (bench/bench_fidelity.py): full-band error 1.44 N*m (paper-rig alone 4.63, paper-literal
# 4.08), 0-10 Hz 1.03 (paper-rig 0.80), 10-500 Hz 0.997 (paper-literal 1.020), speed RMS 0.131 rpm, dyno torque noise
# 0.0295 N*m (paper-literal 0.0312, paper-rig 0.133). Cell noise doubled (0.6 N*m, plant and sensors): 2.62
# (paper-literal 4.87). PM 49.2 deg, GM 15.2 dB (vvdyno-rt design). Not the default yet: its 0-10 Hz error is 1.3x the
# default's; verify response at 0.5 mph/s settles in 80 / 71 ms instead of 39 / 29 ms (the fast filter's 134 rad/s
# instead of eq. 14's 500, and 16-19 % overshoot: inside the regulation's 100 ms, not our 50 ms goal); and a 12 Hz
# compliant shaft rings up into a fault (as with the earlier tuning and paper-literal): the slow feedforward filter
# no longer passes the shaft's torque on at once, which is what damps that mode with the default controller
# (30 Hz: stable).
controller:
  observer:
    kind: kalman                  # steady-state Kalman filters designed on the noise model below (kalman.py)
    powertrain_bandwidth_hz: 1.6  # the vehicle's torque follows its demand with ~0.1 s of lag ...
    demand_walk_nm_per_sqrt_s: 17 # ... and the demand moves ~17 N*m in a second (UDDS x 0.65, default car)
    ff_noise_weight: null         # the feedforward's filter: noise weighted J_veh / J_shaft (what it costs there)
    ff_gate_nm: 6.0               # a gap beyond this between the two filters is a real step: the feedforward takes it at once
  sensors:                        # the noise model: what the cell and the encoder really deliver
    torque_noise_std_nm: 0.3
    torque_resolution_nm: 0.05
    speed_noise_std_rpm: 0.0
    speed_resolution_rpm: 0.1
    speed_filter_rad_s: 400       # the feedback's speed low-pass (the encoder's 0.1 rpm steps stay off the swashplate;
                                  # 300 cost 4 deg of phase margin, PM 44 < 45)
  feedback:
    omega_n_rad_s: 100            # 150 passed the encoder's steps into the dyno torque at 10-100 Hz
    zeta: 1.4                     # the D term's filter pole 2 zeta wn = 280 rad/s: less encoder noise, more phase ...
    slow_pole_rad_s: 40.0         # ... spent on the low-frequency gain 100 rad/s lacks (PM 49.2 deg, GM 15.2 dB: vvdyno-rt design)
  feedforward:
    lambda_rad_s: 150             # the inversion's HF gain lambda/a 54 -> 27: the cell's noise the swashplate cannot follow
