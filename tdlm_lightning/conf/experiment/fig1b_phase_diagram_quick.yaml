# @package _global_
# Quick (qualitative) twin of fig1b_phase_diagram, at 10x the paper's friction (see quick_base):
# M = 400 fixed, N = 1, 2, 3, 4, 6, 8 (ln alpha = 6.0 ... 3.9).
defaults:
  - quick_base
  - _self_

data:
  n_train: 400
fix: M
hydra:
  sweeper:
    params:
      machine.width: 1,2,3,4,6,8
