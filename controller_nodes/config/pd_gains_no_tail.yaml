# PD gains for the bi-rotor without tail, found by birotor tune-pd
# (PSO + Nelder-Mead, thesis ch. 6.1) on 2026-12-12 16:27 UTC.
# command: birotor tune-pd --seed 0 --particles 32 --iterations 50 --nm-evals 600 --starts 20 --duration 4 --workers 2 --out controller_nodes/config/pd_gains_no_tail.yaml
# seed: 0
# total reward over 20 starts x 4 s: 89269.02 (starting gains 76628.82)
# Case-1 p_x 2 % settling from (2, 0): 1.250 s (starting gains 1.480 s)
# evaluations: 2187; starting gains: thesis Table 6.1
# corners (+-3, +-3) not returned from: 0/4 (starting gains 0/4)
pd_controller:
  ros__parameters:
    tail: false
    k_px: 4.0753
    k_dx: 2.6834
    k_py: 7.5037
    k_dy: 4.2249
    k_ptheta: 4.218
    k_dtheta: 0.6686
    k_ptheta_tail: 0.0
    k_dtheta_tail: 0.0
    k_pphi: 0.0
    k_dphi: 0.0
    theta_max: 0.6103
    printed_eq_3_18: false
