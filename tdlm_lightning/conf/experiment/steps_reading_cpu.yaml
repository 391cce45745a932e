# @package _global_
# The other reading of the paper's units: eta = 1e-3 as a damping per step (a friction rate of
# eta / dt = 0.1) and times counted in steps, so the paper's t_w = 5e4 and t* = 5e5 steps are
# t_w = 500 and t* = 5e3 in MD time at dt = 1e-2. Everything else is cpu_base's: M = 500, N = 10
# (ln alpha = 3.9), L = 10, kT = 1e-5, N_s = 2, and N_r = 3 replicas to fit one core.
# Compare its q_l* profile, A_sign(t) and tau_0 with Figs. 2-3 and with fig3_layers_cpu (the rate
# reading, the default). The whole protocol: 5.5e5 MD steps.
# Expected per job: 5e4 MD steps on 2 machines, then 5e5 on 6.
defaults:
  - cpu_base
  - _self_

dynamics:
  friction: 0.1      # eta / dt: eta = 1e-3 per step
replicas:
  n_replicas: 3
  t_w: 500.0         # 5e4 steps
t_max: 5500.0        # t_w + t*, t* = 5e5 steps
