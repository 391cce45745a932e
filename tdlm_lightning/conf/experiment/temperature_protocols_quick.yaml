# @package _global_
# The four temperature protocols (docs/temperature_protocols.md) at the size of s1_temperature_quick
# (10x the paper's friction, see quick_base; M = 200, ln alpha = 4.6 (N = 2), L = 10, no replicas,
# t = 500): the quench into kT = 1e-5, and linear, exponential and stepped (4 jumps) annealing
# from kT = 1e-2, the hottest temperature of that sweep, down to 1e-5 over t in [0, 250].
defaults:
  - quick_base
  - _self_

ln_alpha: 4.6
replicas:
  n_replicas: 1
  t_w: null
dynamics:
  temperature: 1.0e-5
  schedule:
    T_start: 1.0e-2
    t_start: 0.0
    t_end: 250.0
    jumps: 4
hydra:
  sweeper:
    params:
      dynamics.schedule.kind: quench,linear,exponential,stepped
