# @package _global_
# Fig. 3 (and S3-S4): layer-resolved dynamics at ln alpha = 5.3, M = 2000, N = 10, replicas
# spawned at t_w = 1e3, 1e4, 5e4; t_max = max t_w + t* = 5.5e5 is shared, so t* >= 5e5 for every
# t_w. Gives c_l, C_l, q_l, Q_l per layer, tau_l^c(t_w), tau_l^C(t_w) and q_l* at t_w = 5e4.
defaults:
  - paper_base
  - _self_

ln_alpha: 5.3
t_max: 550000.0
hydra:
  sweeper:
    params:
      replicas.t_w: 1000,10000,50000
