# @package _global_
# Fig. 4: P(Q_l^ab) and the clustered 36 x 36 overlap matrix at ln alpha = 4.6 (M = 2000, N = 20),
# (N_s, N_r) = (6, 6), Q_l^ab(t = 1e5, t_w = 1e3) as in the main text. For the P(Q) panels use
# more replicas (replicas.n_samples=20 replicas.n_replicas=8); for S7-S9 (fixed N = 10,
# t = 5e5): fix=N machine.width=10 ln_alpha=0,3.2,6.0 t_max=501000.
defaults:
  - paper_base
  - _self_

ln_alpha: 4.6
replicas:
  n_samples: 6
  n_replicas: 6
  t_w: 1000.0
t_max: 101000.0
