# @package _global_
# Past the embedded data's cap on M: a teacher network labels iid +/-1 inputs with N_0 = 784 and
# N_L = 2 (the MNIST shapes), at one alpha = M/N = 100 (ln alpha = 4.6) and M = 500, 1000, 2000
# (N = 5, 10, 20): does the centre's phase depend on M at fixed alpha? The paper's dynamics
# (cpu_base), L = 10, N_s = 2, N_r = 2, t_w = 1e3 (the paper's tau_0) and t* = 1e3, short enough
# for M = 2000: a step's cost grows about as M N = M^2 / alpha, so that job is the longest by far.
# Expected per job: 1e5 MD steps on 2 machines, then 1e5 on 4.
defaults:
  - cpu_base
  - override /data: teacher
  - _self_

data:
  inputs: random
  n_train: 500
  n_test: 400
machine:
  n_input: 784
  n_output: 2
alpha: 100.0
fix: M
replicas:
  n_samples: 2
  n_replicas: 2
  t_w: 1000.0
t_max: 2000.0
hydra:
  sweeper:
    params:
      data.n_train: 500,1000,2000
