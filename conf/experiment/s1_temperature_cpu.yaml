# @package _global_
# CPU twin of s1_temperature: M = 200, ln alpha = 4.6 (N = 2), the same five temperatures.
defaults:
  - cpu_base
  - _self_

ln_alpha: 4.6
replicas:
  n_replicas: 1
  t_w: null
hydra:
  sweeper:
    params:
      dynamics.temperature: 1e-5,1e-4,1e-3,2e-3,1e-2
