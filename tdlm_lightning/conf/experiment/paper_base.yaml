# @package _global_
# The paper-scale sweep presets' common base: every paper value from the `paper` preset
# (full MNIST, M = 2000, L = 10, T = 1e-5, dt = 1e-2, friction 1e-3, t_w = 5e4, t* = 5e5 in MD
# time, i.e. 5.5e7 MD steps per run: GPU jobs), plus a sweep folder named after the preset.
defaults:
  - paper
  - _self_

fix: M
hydra:
  sweep:
    dir: multirun/${hydra.runtime.choices.experiment}/${now:%Y-%m-%d_%H-%M-%S-%f}
