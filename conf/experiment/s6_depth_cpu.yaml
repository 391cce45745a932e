# @package _global_
# CPU twin of s6_depth: M = 200, N = 4 (ln alpha = 3.9), L = 4, 6, 8, 10.
defaults:
  - cpu_base
  - _self_

hydra:
  sweeper:
    params:
      machine.depth: 4,6,8,10
