# @package _global_
# CPU twin of table_s1_fixed_n: N = 10 fixed, M = 10 ... 500 (ln alpha = 0 ... 3.9), the part of
# Table S1 that fits in the 1,000 embedded images with M_test = 200.
defaults:
  - cpu_base
  - _self_

machine:
  width: 10
hydra:
  sweeper:
    params:
      data.n_train: 10,20,40,80,160,250,500
