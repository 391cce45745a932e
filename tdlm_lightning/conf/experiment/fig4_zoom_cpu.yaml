# @package _global_
# Fig. 4c,f at CPU size with the paper's dynamics (see cpu_base): one sample grown to N_r = 40
# replicas at t_w = 1e3, so that the clustered 40 x 40 Q_l^ab matrix shows the structure inside
# one solid (the paper's zoom on a typical sample). M = 500, ln alpha = 4.6 (N = 5) as in
# fig4_overlaps_cpu; t* = 1e3.
# Expected per job: 2e5 MD steps (1e5 on 1 machine, then 1e5 on 40).
defaults:
  - cpu_base
  - _self_

ln_alpha: 4.6
replicas:
  n_samples: 1
  n_replicas: 40
  t_w: 1000.0
t_max: 2000.0
