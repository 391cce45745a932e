# @package _global_
# Quick (qualitative) twin of fig4_zoom, at 10x the paper's friction (see quick_base):
# M = 200, ln alpha = 4.6 (N = 2), one sample with N_r = 40 replicas, t_w = 100, t* = 400.
defaults:
  - quick_base
  - _self_

ln_alpha: 4.6
replicas:
  n_samples: 1
  n_replicas: 40
  t_w: 100.0
t_max: 500.0
