# @package _global_
# CPU twin of fig3_layers: M = 200, ln alpha = 3.9 (N = 4), t_w = 30, 100, 200, t* >= 400.
defaults:
  - cpu_base
  - _self_

t_max: 600.0       # max t_w + t*

hydra:
  sweeper:
    params:
      replicas.t_w: 30,100,200
