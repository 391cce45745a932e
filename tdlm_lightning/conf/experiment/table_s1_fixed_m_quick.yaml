# @package _global_
# Quick (qualitative) twin of table_s1_fixed_m, at 10x the paper's friction (see quick_base):
# M = 400 fixed, ln alpha = 3.9, 4.6, 5.3, 6.0 (N = 8, 4, 2, 1).
defaults:
  - quick_base
  - _self_

data:
  n_train: 400
fix: M
ln_alpha: 3.9
hydra:
  sweeper:
    params:
      ln_alpha: 3.9,4.6,5.3,6.0
