# @package _global_
# CPU twin of fig3_layers: M = 200, ln alpha = 3.9 (N = 4), t_w = 10, 30, 50, t* >= 100.
defaults:
  - cpu_base
  - _self_

hydra:
  sweeper:
    params:
      replicas.t_w: 10,30,50
