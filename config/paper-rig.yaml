# The paper's rig (DSCC2014-6290 §4) with the identified controller model of eq. 12 and our best tuning.
# All units are in the field names. Layer on top: vvdyno-rt sim -c config/paper-rig.yaml -c my-vehicle.yaml
rig:
  j_dyno_kgm2: 0.2436
  j_trans_kgm2: 0.0064
  damping_nms_per_rad: 0.0667
  efficiency: 0.8
  swash_time_constant_s: 0.18     # 1/a
  dp_nominal_psi: 2100
  displacement_max_cc_per_rev: 63.34  # K = eta dP Dmax / 2pi = 116.8 N*m per U, eq. 10
vehicle:
  name: default-car
  mass_kg: 1500
  wheel_radius_m: 0.30
  final_drive_ratio: 4.0          # J_veh = 8.44 kg m^2, J_shaft / J_veh = 3.0 %
  road_load: {kind: physical, crr: 0.010, cd_a_m2: 0.70, air_density_kg_m3: 1.2}
controller:
  observer:
    kind: poles                   # eq. 14 at pole_rad_s; kalman: config/noise-aware.yaml (docs/controller.md#noise-aware-layer)
    powertrain_bandwidth_hz: 1.6  # the vehicle's torque follows its demand with ~0.1 s of lag ...
    demand_walk_nm_per_sqrt_s: 17 # ... and the demand moves ~17 N*m in a second (UDDS x 0.65, default car)
    ff_noise_weight: null         # the feedforward's filter: noise weighted J_veh / J_shaft (what it costs there)
    ff_gate_nm: 6.0               # a gap beyond this between the two filters is a real step: the feedforward takes it at once
    pole_rad_s: 500               # kind: poles (eq. 14)
    order: 3
  sensors:                        # the noise model: what the cell and the encoder really deliver
    torque_sign: 1
    torque_offset_nm: 0.0
    torque_noise_std_nm: 0.3
    torque_resolution_nm: 0.05
    speed_noise_std_rpm: 0.0
    speed_resolution_rpm: 0.1
    speed_filter_rad_s: null      # the feedback's speed low-pass (none: the default's feedback gain is low enough)
    speed_estimator: reading      # the encoder's reading (noise-aware.yaml: interval)
    dp_filter_rad_s: 3            # the dP the pressure compensation reads, low-passed: the power unit moves it on
                                  # seconds, a dP sensor's noise would reach the dyno torque
  feedforward:
    enabled: true
    lambda_rad_s: 300
    damping_compensation: true
    pressure_compensation: true
    k_source: model               # K, a, b from the identified model below (eq. 12): a real mismatch
    prediction_s: 0.0             # T_veh extrapolation: 6 ms cost 0.46 N*m on full UDDS (1.54 vs 1.08)
    adapt_rate_per_s: 0.5         # per-quadrant torque-gain adaptation (pumping / motoring efficiency)
    inversion: model              # swashplate model that knows |U| <= 1: the fastest torque step (verify response)
  feedback:
    structure: series
    model: {k: 2835, p1: 5.6028, p2: 0.2972}   # eq. 12
    omega_n_rad_s: 150             # PM 66 deg, GM 19 dB with one sample of delay (vvdyno-rt design)
    zeta: 1.0
    slow_pole_rad_s: 5.0           # the mechanical pole (0.30 rad/s) moved, not cancelled: no slow tail after a disturbance
    recovery_tau_s: 0.3            # after saturation, hand back the speed error gently ...
    recovery_torque_nm: 1.0        # ... with at most 1 N*m of extra dyno torque (verify response: no overshoot)
    recovery_max_tau_s: 1.0        # ... unless a large error would then take longer than this time constant
  limits: {u_min: -1.0, u_max: 1.0, safe_u: 0.0}
loop:
  rate_hz: 1000
