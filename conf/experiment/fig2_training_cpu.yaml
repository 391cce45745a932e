# @package _global_
# CPU twin of fig2_training: M = 200, ln alpha = 3.9, t_w = 10, 30, 100, 200 and t* >= 400.
defaults:
  - cpu_base
  - _self_

t_max: 600.0       # max t_w + t*

hydra:
  sweeper:
    params:
      replicas.t_w: 10,30,100,200
