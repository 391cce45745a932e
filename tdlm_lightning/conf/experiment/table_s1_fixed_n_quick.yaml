# @package _global_
# Quick (qualitative) twin of table_s1_fixed_n, at 10x the paper's friction (see quick_base):
# N = 10 fixed, M = 10 ... 500 (ln alpha = 0 ... 3.9), the part of Table S1
# that fits in the 1,000 embedded images with M_test = 200.
defaults:
  - quick_base
  - _self_

machine:
  width: 10
hydra:
  sweeper:
    params:
      data.n_train: 10,20,40,80,160,250,500
