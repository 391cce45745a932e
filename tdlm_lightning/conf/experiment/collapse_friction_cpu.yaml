# @package _global_
# Does the collapse time of the centre scale as 1/friction? collapse_temperature_cpu's machines
# at kT = 1e-5 (M = 500, N = 5, L = 10, N_s = 2, no replicas, to t = 2e4) at half and twice the
# paper's friction; the paper's friction itself is collapse_temperature_cpu's kT = 1e-5 job, and
# `dynamics.scheme=paper` (the literal Appendix C update) is one more job of this preset, run
# without -m (at the paper's friction). t = 2e4 is twice the paper's tau_th ~ 1e4.
# Expected per job: 2e6 MD steps on N_s = 2 machines.
defaults:
  - cpu_base
  - _self_

ln_alpha: 4.6
replicas:
  n_replicas: 1
  t_w: null
t_max: 20000.0
hydra:
  sweeper:
    params:
      dynamics.friction: 5e-4,2e-3
