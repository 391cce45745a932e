# @package _global_
# Fig. 1b: the ln alpha - l phase diagram coloured by q_l* = q_l(t* = 5e5, t_w = 5e4), L = 10,
# M = 2000 fixed and N varied from 5 to the paper's N_max = 40 (ln alpha = 6.0 ... 3.9), on a
# denser grid than Table S1 so that the xi_s ~ ln alpha fit (Eq. 1) has seven points.
defaults:
  - paper_base
  - _self_

fix: M
hydra:
  sweeper:
    params:
      machine.width: 5,7,10,14,20,28,40
