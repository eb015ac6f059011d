# Issue 11: the controller designed against the sensors' noise. Layer it on the rig:
#   vvdyno-rt sim -c config/paper-rig.yaml -c config/noise-aware.yaml
# Full UDDS x 0.65, seed 1 (bench/bench_fidelity.py): full-band error 1.20 N*m (paper-rig alone 4.63, paper-literal
# 4.08), 0-10 Hz 0.754 (paper-rig 0.81), 10-500 Hz 0.936 (paper-literal 1.020), speed RMS 0.064 rpm, dyno torque
# noise 0.0280 N*m (paper-literal 0.0312, paper-rig 0.133). Cell noise doubled in the plant: 1.66 (paper-literal 4.87).
# PM 58.2 deg, GM 17.8 dB on the interval estimator's linear surrogate (vvdyno-rt design; the estimator is nonlinear:
# bench/bench_interval_speed.py measures it off-model, docs/measurements.md). Not the default yet: verify response at 0.5 mph/s
# settles in 70 / 60 ms instead of 39 / 29 (inside the regulation's 100 ms, not our 50 ms goal), a K error costs it
# more than the default (K +20 %: 10-500 Hz 1.16), and on a driveline with a torsional mode below ~18 Hz the slow
# feedforward filter rings the mode up (without the guard below: OSCILLATION at 2.2-5.0 s on 9-16 Hz shafts); the
# resonance guard falls back to the default's fast path at 0.9-2.1 s (5 Hz: 27 s) and the run goes on at ~5.3 N*m at
# the flange (the default: 4.8); 20-50 Hz: no fallback, 1.44-1.21 N*m.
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
    speed_filter_rad_s: null      # no low-pass on the feedback's speed: the interval estimator keeps the encoder's
    speed_estimator: interval     # 0.1 rpm steps off the swashplate instead (control/interval_speed.py: the shaft's
    interval_pull_rad_s: 100      # physics held within +-0.05 rpm of the reading; the low-pass at 400 rad/s cost the
    interval_bias_gain: 0.03      # phase that capped omega_n at 130). It assumes the cell ROUNDS its speed.
  feedback:
    omega_n_rad_s: 220            # with the band boost below, PM 58.2 deg, GM 17.8 dB (vvdyno-rt design; the linear
                                  # surrogate: the raw reading, which the estimate is where its model holds)
    zeta: 1.55                    # the D term's filter pole 2 zeta wn = 400 rad/s
    slow_pole_rad_s: 25.0
    boost_hz: 1.2                 # x1.8 loop gain at 1.2 Hz, where the tip-ins' error is, falling off above: ...
    boost_q: 0.7
    boost_gain: 0.8               # ... found with the loop by Nelder-Mead at PM >= 46 deg (docs/measurements.md; lower margins buy more)
  feedforward:
    lambda_rad_s: 120             # the inversion's HF gain lambda/a 54 -> 22: the cell's noise the swashplate cannot follow
  resonance_guard:                # a driveline mode below ~18 Hz, which the slow feedforward filter rings up into the
    enabled: true                 # OSCILLATION fault: 10 half-cycles in a row of the cell torque in 4-25 Hz, each
    band_hz: [4, 25]              # >= 0.5 N m and >= 0.7x the one before (a ring that holds or grows), switch the
    amplitude_nm: 0.5             # feedforward to the default's fast path (eq. 14 at 500 rad/s, the inversion at
    lobes: 10                     # lambda 300) and the feedback's speed to the reading low-passed at 400 rad/s, for
    growth_min: 0.7               # the controller's life: a wall at the mode again. 4-25 Hz and 10 half-cycles (1 s
    lambda_rad_s: 300             # of a 5 Hz ring, 0.4 s at 12 Hz): 4 lobes from 4 Hz tripped on US06's tip-ins
    speed_filter_rad_s: 400
