# @package _global_
# CPU twin of fig2_training: M = 200, ln alpha = 3.9, t_w = 5, 15, 30, 50 and t* >= 100.
defaults:
  - cpu_base
  - _self_

hydra:
  sweeper:
    params:
      replicas.t_w: 5,15,30,50
