# @package _global_
# s1_temperature at CPU size with the paper's dynamics (see cpu_base): M = 500, ln alpha = 4.6
# (N = 5), no replicas, t_max = 3e4 (past tau_th ~ 1e4), the paper's five temperatures (the only
# preset that changes kT from 1e-5).
# Expected per job: 3e6 MD steps on N_s = 2 machines.
defaults:
  - cpu_base
  - _self_

ln_alpha: 4.6
replicas:
  n_replicas: 1
  t_w: null
t_max: 30000.0
hydra:
  sweeper:
    params:
      dynamics.temperature: 1e-5,1e-4,1e-3,2e-3,1e-2
