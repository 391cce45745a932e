# @package _global_
# A seconds-long run that touches every output (replicas, overlaps, layer profile): for a first
# check of an install and for the tests. 100 MD steps of a tiny machine, no physics to read.
data:
  n_train: 20
  n_test: 20
machine:
  width: 4
  depth: 4
replicas:
  n_samples: 2
  n_replicas: 3
  t_w: 0.3
observe:
  points_per_decade: 4
t_max: 1.0
trainer:
  enable_progress_bar: false
logger:
  tensorboard: false

hydra:
  sweep:
    dir: multirun/${hydra.runtime.choices.experiment}/${now:%Y-%m-%d_%H-%M-%S-%f}
