# @package _global_
# Quick (qualitative) twin of s6_depth, at 10x the paper's friction (see quick_base):
# M = 200, N = 4 (ln alpha = 3.9), L = 4, 6, 8, 10.
defaults:
  - quick_base
  - _self_

hydra:
  sweeper:
    params:
      machine.depth: 4,6,8,10
