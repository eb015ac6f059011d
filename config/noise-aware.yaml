# Issue 11: the controller designed against the sensors' noise. Layer it on the rig:
#   vvdyno-rt sim -c config/paper-rig.yaml -c config/noise-aware.yaml
# Full UDDS x 0.65, seed 1 (bench/bench_fidelity.py): full-band error 1.48 N*m (paper-rig alone 4.63, paper-literal
# 4.08), 10-500 Hz 1.05 (paper-literal 1.02), dyno torque noise 0.031 N*m (paper-rig 0.133). Not the default yet:
# it costs phase margin (66 -> 44 deg) and verify response at 0.5 mph/s settles in 79 / 69 ms instead of 39 / 29 ms
# (still inside the regulation's 100 ms, not inside our 50 ms goal); see the README.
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
    speed_filter_rad_s: 300       # the feedback's speed low-pass (the encoder's 0.1 rpm steps stay off the swashplate)
  feedback:
    omega_n_rad_s: 100            # 150 passed the encoder's steps into the dyno torque at 10-100 Hz
    slow_pole_rad_s: 25.0         # the low-frequency gain 100 rad/s lacks (PM 44 deg, GM 13 dB: vvdyno-rt design)
