# @package _global_
# Quick (qualitative) twin of fig4_overlaps, at 10x the paper's friction (see quick_base):
# M = 200, ln alpha = 4.6 (N = 2), (N_s, N_r) = (4, 6), t_w = 100, t* = 400.
defaults:
  - quick_base
  - _self_

ln_alpha: 4.6
replicas:
  n_samples: 4
  n_replicas: 6
  t_w: 100.0
t_max: 500.0
