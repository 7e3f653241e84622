# PLACEHOLDER: thesis Table 6.1 gains until birotor tune-pd has run.
pd_controller:
  ros__parameters:
    k_px: 3.42
    k_dx: 2.78
    k_py: 5.18
    k_dy: 3.18
    k_ptheta: 4.4
    k_dtheta: 1.11
    k_ptheta_tail: 3.43
    k_dtheta_tail: 0.93
    k_pphi: -0.8
    k_dphi: 1.0
    theta_max: 0.6
    printed_eq_3_18: false
