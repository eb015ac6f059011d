# The default car (the embedded defaults and config/paper-rig.yaml): physical road-load terms.
# Layer it on the rig:  vvdyno-rt sim -c config/paper-rig.yaml -c config/vehicles/default-car.yaml
#   J_veh = M (R_w / R_diff)^2 = 1500 * (0.30 / 4.0)^2 = 8.44 kg m^2  ->  J_shaft / J_veh = 0.25 / 8.44 = 3.0 %
#   80 mph = 4554 rpm at the shaft (overspeed 6000 rpm)
#   dyno capacity (116.8 N m per U at 2100 psi, 85 % usable): about 1 mph/s accelerating, 2 mph/s decelerating
#   over 10-40 mph (vvdyno-rt verify inertia prints the limits it derives)
vehicle:
  name: default-car
  mass_kg: 1500
  wheel_radius_m: 0.30
  final_drive_ratio: 4.0
  rotating_inertia_kgm2: 0.0
  grade_percent: 0.0
  road_load:
    kind: physical
    crr: 0.010                    # F_roll = m g C_rr = 147 N
    cd_a_m2: 0.70                 # F_aero = 1/2 rho CdA v^2 = 0.42 N/(m/s)^2 * v^2
    air_density_kg_m3: 1.2
