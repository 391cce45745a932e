# @package _global_
# Table S1, fixed M = 2000: N = M / alpha for ln alpha = 3.9, 4.6, 5.3, 6.0 (N = 40, 20, 10, 5).
# Feeds Figs. 2a-b, 2e-f (E*, A*), S5a (q_l*) and the phase diagram of Fig. 1b.
defaults:
  - paper_base
  - _self_

fix: M
ln_alpha: 5.3
hydra:
  sweeper:
    params:
      ln_alpha: 3.9,4.6,5.3,6.0
