# @package _global_
# The alpha-collapse test (SI S3) at the paper's size and dynamics, for a GPU: one storage ratio,
# alpha = M/N = 200 (ln alpha = 5.3, the paper's), at three sizes N = 5, 10, 20 (M = 1000, 2000,
# 4000), each on random data (iid +/-1 inputs and labels, N_0 = N_L = N) and on full MNIST 0/1.
# The theory has q_l* depend on M and N only through alpha for random data; `tdlm-analyze`
# draws the q_l* profiles of the sizes on top of each other with their spread against the error
# bars (docs/data_scenarios.md). Expected per job: 5.5e7 MD steps (t_w = 5e4, t* = 5e5).
defaults:
  - paper_base
  - _self_

alpha: 200.0
fix: N             # N is swept, M = alpha N

hydra:
  sweeper:
    params:
      data: random,torchvision
      machine.width: 5,10,20
