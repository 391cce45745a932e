# @package _global_
# Table S1, fixed N = 10: the listed M values (ln alpha = 0 ... 6.0). They are not exactly
# round(10 exp(ln alpha)) (e.g. M = 250 for 3.2), so M itself is swept. M = 4000 exceeds
# Appendix A's 2000 training images but exists in full MNIST (12,665 images of 0 and 1).
# Feeds Figs. 2c-d, 2f (A*(alpha), maximum near ln alpha = 3.2) and S5b.
defaults:
  - paper_base
  - _self_

machine:
  width: 10
hydra:
  sweeper:
    params:
      data.n_train: 10,20,40,80,160,250,500,1000,2000,4000
