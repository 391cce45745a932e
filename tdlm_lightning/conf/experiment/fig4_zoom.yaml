# @package _global_
# Fig. 4c,f: one typical sample zoomed in, N_r = 40 replicas of it spawned at t_w = 1e3, its
# clustered 40 x 40 Q_l^ab matrix with dendrogram and P(Q_l^ab) at t = 1e5, at ln alpha = 4.6
# (M = 2000, N = 20) as in fig4_overlaps.
defaults:
  - paper_base
  - _self_

ln_alpha: 4.6
replicas:
  n_samples: 1
  n_replicas: 40
  t_w: 1000.0
t_max: 101000.0
