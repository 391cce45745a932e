# @package _global_
# Quick (qualitative) twin of fig2_training, at 10x the paper's friction (see quick_base):
# M = 200, ln alpha = 3.9, t_w = 10, 30, 100, 200 and t* >= 400.
defaults:
  - quick_base
  - _self_

t_max: 600.0       # max t_w + t*

hydra:
  sweeper:
    params:
      replicas.t_w: 10,30,100,200
