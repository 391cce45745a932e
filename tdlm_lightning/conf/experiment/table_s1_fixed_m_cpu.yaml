# @package _global_
# table_s1_fixed_m at CPU size with the paper's dynamics (see cpu_base): M = 500 fixed,
# ln alpha = 3.9, 4.6 (N = 10, 5: Table S1's values) and 5.1 (N = 3). Table S1's 5.3 and 6.0
# give N = 2 and 1 at M = 500, whose output field cannot reach the +/-1 labels (see cpu_base);
# 5.1 stands in as the most constrained point that can. t_w = 1e3, t* = 1e4.
# Expected per job: 1.1e6 MD steps (1e5 on 2 machines, then 1e6 on 8).
defaults:
  - cpu_base
  - _self_

fix: M
ln_alpha: 3.9
hydra:
  sweeper:
    params:
      ln_alpha: 3.9,4.6,5.1
