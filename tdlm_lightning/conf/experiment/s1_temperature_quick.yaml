# @package _global_
# Quick (qualitative) twin of s1_temperature, at 10x the paper's friction (see quick_base):
# M = 200, ln alpha = 4.6 (N = 2), the same five temperatures.
defaults:
  - quick_base
  - _self_

ln_alpha: 4.6
replicas:
  n_replicas: 1
  t_w: null
hydra:
  sweeper:
    params:
      dynamics.temperature: 1e-5,1e-4,1e-3,2e-3,1e-2
