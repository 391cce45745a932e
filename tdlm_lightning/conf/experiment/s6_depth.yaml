# @package _global_
# Fig. S6: depth L = 5, 7, 10, 12, 15 at ln alpha = 5.3 (M = 2000, N = 10); the claim is that for
# L >= 10 more depth adds only liquid layers (xi_s stays).
defaults:
  - paper_base
  - _self_

ln_alpha: 5.3
hydra:
  sweeper:
    params:
      machine.depth: 5,7,10,12,15
