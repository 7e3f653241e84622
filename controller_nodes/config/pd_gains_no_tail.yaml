# PLACEHOLDER: thesis Table 6.1 gains until birotor tune-pd has run.
pd_controller:
  ros__parameters:
    k_px: 3.23
    k_dx: 2.57
    k_py: 4.45
    k_dy: 2.89
    k_ptheta: 11.79
    k_dtheta: 2.4
    k_ptheta_tail: 0.0
    k_dtheta_tail: 0.0
    k_pphi: 0.0
    k_dphi: 0.0
    theta_max: 0.6
    printed_eq_3_18: false
