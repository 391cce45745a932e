# @package _global_
# Every value of the paper (Appendices A-C, main text), for a GPU: ln alpha = 5.3 (M = 2000,
# N = 10), L = 10, T = 1e-5, dt = 1e-2, friction 1e-3, t_w = 5e4 and t* = 5e5 in MD time.
# Needs full MNIST on disk: data.root=<folder holding MNIST/raw> (or MNIST_ROOT).
defaults:
  - override /data: torchvision
  - override /trainer: gpu

data:
  n_train: 2000
  n_test: 400
machine:
  width: 10
  depth: 10
dynamics:
  scheme: baoa
  dt: 1.0e-2
  temperature: 1.0e-5
  friction: 1.0e-3
replicas:
  n_samples: 20
  n_replicas: 8
  t_w: 5.0e+4
t_max: 5.5e+5      # t_w + t*
observe:
  points_per_decade: 10
checkpoint:
  every_steps: 1000000
