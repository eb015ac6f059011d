# The emulator's truth for the paper's rig: the PHYSICAL model of eq. 10 (K 116.8 N*m/U, 1/a 0.18 s,
# b 0.0667), so the controller's eq. 12 model (K 126.5) is a real mismatch.
shaft: {j_dyno_kgm2: 0.2436, j_trans_kgm2: 0.0064, damping_nms_per_rad: 0.0667}
# optional rig features, all off here (the default plant): a compliant shaft
#   shaft: {resonance_hz: 12, resonance_damping_ratio: 0.02}        # 5-50 Hz; k, c derived from J_trans, J_dyno
#   actuator: {slew_rate_max_per_s: 5}                              # |dD/dt| limit on the swashplate
#   pressure: {sensor_rate_hz: 100, sensor_noise_std_psi: 5}        # the reported dP: sampled, held, noisy
actuator:
  swash_time_constant_s: 0.18
  displacement_max_cc_per_rev: 63.34
  efficiency_pumping: 0.83        # dyno absorbing
  efficiency_motoring: 0.77       # dyno driving
  u_min: -1.0
  u_max: 1.0
  command_timeout_ms: 10
pressure: {nominal_psi: 2100, min_psi: 2000, max_psi: 2200, hpu_time_constant_s: 2.0, accumulator_psi_per_kj: 5}   # moves within 2026-2191 psi on UDDS
torque_cell: {noise_std_nm: 0.3, resolution_nm: 0.05, speed_resolution_rpm: 0.1, delay_samples: 1, sign: 1, offset_nm: 0.0}
powertrain: {time_constant_s: 0.1, torque_limit_nm: 95}
driver: {cycle: udds, speed_scale: 0.65, min_speed_mps: 1.0, kp_n_per_mps: 3000, ki_n_per_m: 600, preview_s: 0.3}
seed: 1
