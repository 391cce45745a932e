# @package _global_
# s6_depth at CPU size with the paper's dynamics (see cpu_base): M = 400, N = 10
# (ln alpha = 3.7), the paper's depths L = 5, 7, 10, 12, 15, t_w = 1e3, t* = 1e4. M = 400 rather
# than 500 because a step's cost grows with L, and L = 15 at M = 500 would not fit the budget.
# Expected per job: 1.1e6 MD steps (1e5 on 2 machines, then 1e6 on 8).
defaults:
  - cpu_base
  - _self_

data:
  n_train: 400
hydra:
  sweeper:
    params:
      machine.depth: 5,7,10,12,15
