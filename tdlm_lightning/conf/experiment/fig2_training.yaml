# @package _global_
# Fig. 2g-h (and S2): aging at ln alpha = 5.3, M = 2000, replicas spawned at several t_w.
# Each run has its own t_w; t_max = max t_w + t* is shared, so the CLI reads c*, C*, q*, Q* at
# the largest t reached by every t_w (here t* = 5e5). E(t), A(t) of Fig. 2a-f: table_s1_*.
defaults:
  - paper_base
  - _self_

ln_alpha: 5.3
t_max: 600000.0
hydra:
  sweeper:
    params:
      replicas.t_w: 100,1000,10000,50000,100000
