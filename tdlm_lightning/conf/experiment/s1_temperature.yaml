# @package _global_
# Fig. S1: E(t)/E(0) and A(t) at several temperatures, M = 2000, ln alpha = 4.6 (N = 20); the
# claim is that A* is the same for T <= 2e-3 and worse at T = 1e-2. No replicas are needed.
defaults:
  - paper_base
  - _self_

ln_alpha: 4.6
replicas:
  n_replicas: 1
  t_w: null
t_max: 500000.0
hydra:
  sweeper:
    params:
      dynamics.temperature: 1e-5,1e-4,1e-3,2e-3,1e-2
