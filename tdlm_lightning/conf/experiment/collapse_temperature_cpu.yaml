# @package _global_
# The temperature sweep without replicas taken to t = 2e4, twice the paper's tau_th ~ 1e4: does
# the centre collapse without a spawn, and how does that depend on kT; the sign network once the
# machine has cooled to the bath. s1_temperature_cpu's machines (M = 500, N = 5, ln alpha = 4.6,
# L = 10, N_s = 2, the paper's five temperatures).
# Expected per job: 2e6 MD steps on N_s = 2 machines.
defaults:
  - s1_temperature_cpu
  - _self_

t_max: 20000.0
