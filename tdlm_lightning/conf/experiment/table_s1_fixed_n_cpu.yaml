# @package _global_
# table_s1_fixed_n at CPU size with the paper's dynamics (see cpu_base): N = 10 fixed,
# M = 10, 20, 40, 80, 160, 250, 500 (ln alpha = 0 ... 3.9), the part of Table S1 that fits in
# the 1,000 embedded images with M_test = 400; t_w = 1e3, t* = 1e4.
# Expected per job: 1.1e6 MD steps (1e5 on 2 machines, then 1e6 on 8; M = 500 is the largest).
defaults:
  - cpu_base
  - _self_

machine:
  width: 10
hydra:
  sweeper:
    params:
      data.n_train: 10,20,40,80,160,250,500
