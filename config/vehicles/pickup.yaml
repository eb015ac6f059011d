# A full-size pickup (2600 kg test weight) with typical coastdown target coefficients in lbf units.
# Layer it on the rig:  vvdyno-rt verify coastdown -c config/paper-rig.yaml -c config/vehicles/pickup.yaml
#
# The paper rig cannot hold this pickup at its real axle ratio. With R_w 0.39 m and a 3.73 final drive
# (R_w / R_diff = 0.1046 m/rad, J_veh = 28.4 kg m^2, J_shaft / J_veh = 0.88 %) the dyno would have to absorb
#   1 mph/s at 40 mph: (J_veh - J_shaft) dw/dt + T_drag - b w = 120.6 + 56.3 - 11.4 = 165 N m = 1.42 U
#   steady 80 mph:     T_drag - b w = 143.7 - 22.8 = 121 N m = 1.04 U
# against 116.8 N m per unit U at 2100 psi (U in [-1, 1]). So this preset puts the pickup behind an
# overall shaft-to-wheel ratio of 6.0 (R_w / R_diff = 0.065 m/rad), the lowest ratio that still leaves
# 15 % torque headroom at 1 mph/s over 10-40 mph:
#   J_veh = 2600 * 0.065^2 = 10.99 kg m^2, J_shaft / J_veh = 2.3 % (paper's car: 3.0 %)
#   1 mph/s at 40 mph: 0.77 U accelerating, 0.54 U decelerating; steady 80 mph: 0.45 U
#   80 mph = 5254 rpm at the shaft (overspeed 6000 rpm)
# To see the real axle refused:  --set vehicle.final_drive_ratio=3.73
vehicle:
  name: pickup
  mass_kg: 2600
  wheel_radius_m: 0.39            # 275/65R18
  final_drive_ratio: 6.0          # real axle 3.73; see above
  rotating_inertia_kgm2: 0.0
  grade_percent: 0.0
  road_load:
    kind: coastdown               # F = A + B v + C v^2 (target coefficients, customary units)
    a_lbf: 45.0                   # 200.2 N
    b_lbf_per_mph: 0.50           # 4.975 N/(m/s)
    c_lbf_per_mph2: 0.035         # 0.7790 N/(m/s)^2
