# @package _global_
# fig2_training at CPU size with the paper's dynamics (see cpu_base): M = 500, N = 10
# (ln alpha = 3.9), replicas spawned at t_w = 100, 300, 1000, 3000 (bracketing tau_0 ~ 1e3);
# t_max = max t_w + t* = 1.3e4 is shared, so t* >= 1e4 for every t_w.
# Expected per job: 1.3e6 MD steps (t_w / dt on 2 machines, the rest on 8).
defaults:
  - cpu_base
  - _self_

t_max: 13000.0     # max t_w + t*

hydra:
  sweeper:
    params:
      replicas.t_w: 100,300,1000,3000
