# @package _global_
# Replicas spawned after the machine has cooled to the bath (t_w = 1e4, the paper's tau_th):
# `replicas.velocities` maxwell (fresh velocities at kT, the paper's spawn) against inherit (the
# sample's own velocities, replicas that differ only by their noise), the control that tells age
# from quench. M = 500, N = 5 (ln alpha = 4.6), L = 10, N_s = 2, N_r = 4, t* = 4e3. Both runs share
# the trajectory up to t_w: the inherit run starts from the maxwell run's before_t_w.ckpt.
# Expected per job: 1e6 MD steps on 2 machines, then 4e5 on 8 (the inherit run: the 4e5 only).
defaults:
  - cpu_base
  - _self_

ln_alpha: 4.6
replicas:
  t_w: 10000.0
t_max: 14000.0
checkpoint:
  every_steps: 200000
