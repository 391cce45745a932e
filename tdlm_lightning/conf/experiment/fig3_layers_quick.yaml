# @package _global_
# Quick (qualitative) twin of fig3_layers, at 10x the paper's friction (see quick_base):
# M = 200, ln alpha = 3.9 (N = 4), t_w = 30, 100, 200, t* >= 400.
defaults:
  - quick_base
  - _self_

t_max: 600.0       # max t_w + t*

hydra:
  sweeper:
    params:
      replicas.t_w: 30,100,200
