# @package _global_
# fig4_overlaps at CPU size with the paper's dynamics (see cpu_base): M = 500, ln alpha = 4.6
# (N = 5), (N_s, N_r) = (4, 4) (a 16 x 16 overlap matrix), Q_l^ab at t* = 1e4 after the paper's
# t_w = 1e3 (the paper takes t = 1e5). For fixed N = 10 (S7-S8): fix=N machine.width=10
# ln_alpha=0,3.2 (ln alpha = 6.0 would need M = 4,000).
# Expected per job: 1.1e6 MD steps (1e5 on 4 machines, then 1e6 on 16).
defaults:
  - cpu_base
  - _self_

ln_alpha: 4.6
replicas:
  n_samples: 4
  n_replicas: 4
  t_w: 1000.0
t_max: 11000.0
