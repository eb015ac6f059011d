# The paper's controller as printed (DSCC2014-6290 §5): inner P loop Kp = 0.001 around the dyno,
# C(s) of eq. 19 designed around Gp of eq. 11 WITH ITS PRINTED GAIN 158.7 (the design derives 35.3 for
# T0 = 100/(s^2+20s+100); 158.7 = 4.5x that), observer poles at 500 rad/s, no damping or pressure compensation.
# Layer it on the rig:  vvdyno-rt sim -c config/paper-rig.yaml -c config/paper-literal.yaml
controller:
  observer: {kind: poles, pole_rad_s: 500, order: 2}   # eq. 14: bandwidth only, no noise model
  sensors: {speed_filter_rad_s: null}            # the feedback sees the encoder as it is
  feedforward:
    lambda_rad_s: 60
    damping_compensation: false
    pressure_compensation: false
    k_source: model
    prediction_s: 0.0
    adapt_rate_per_s: 0.0
    inversion: tustin                            # eq. 16 as a linear filter
  feedback:
    structure: paper
    model: {k: 2835, p1: 5.6028, p2: 0.2972}   # eq. 12, the open-loop model the inversion uses
    kp_inner: 0.001
    inner_model_num: 2.835                       # eq. 11
    inner_model_den: [5.9, 4.5]
    omega_n_rad_s: 10
    zeta: 1.0
    gain_override: 158.7                         # eq. 19 as printed
    slow_pole_rad_s: null                        # C cancels both model poles (the Youla design of the paper)
    recovery_tau_s: 0.0                          # no saturation recovery
