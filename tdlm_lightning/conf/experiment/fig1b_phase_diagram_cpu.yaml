# @package _global_
# fig1b_phase_diagram at CPU size with the paper's dynamics (see cpu_base): M = 500 fixed,
# N = 3, 4, 5, 6, 8, 10 (ln alpha = 5.1, 4.8, 4.6, 4.4, 4.1, 3.9), t_w = 1e3, t* = 1e4.
# N = 1, 2 are left out (their output field cannot reach the +/-1 labels, see cpu_base), and
# N > 10 too: a step's cost grows with N, and N = 14 or 20 would not fit the per-job budget.
# Expected per job: 1.1e6 MD steps (1e5 on 2 machines, then 1e6 on 8).
defaults:
  - cpu_base
  - _self_

fix: M
hydra:
  sweeper:
    params:
      machine.width: 3,4,5,6,8,10
