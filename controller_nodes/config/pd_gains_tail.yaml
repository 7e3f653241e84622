# PD gains for the bi-rotor with tail, found by birotor tune-pd
# (PSO + Nelder-Mead, thesis ch. 6.1) on 2026-12-12 16:54 UTC.
# command: birotor tune-pd --tail --seed 0 --particles 32 --iterations 50 --nm-evals 600 --starts 20 --duration 4 --workers 2 --out controller_nodes/config/pd_gains_tail.yaml
# seed: 0
# total reward over 20 starts x 4 s: 88936.24 (starting gains 78615.47)
# Case-1 p_x 2 % settling from (2, 0): 1.300 s (starting gains 2.870 s)
# evaluations: 2234; starting gains: thesis Table 6.1
# corners (+-3, +-3) not returned from: 0/4 (starting gains 0/4)
pd_controller:
  ros__parameters:
    tail: true
    k_px: 3.8146
    k_dx: 2.4369
    k_py: 6.9954
    k_dy: 3.9265
    k_ptheta: 2.4385
    k_dtheta: 0.2976
    k_ptheta_tail: 9.1182
    k_dtheta_tail: 1.0643
    k_pphi: 5.2028
    k_dphi: 0.3708
    theta_max: 0.5844
    printed_eq_3_18: false
