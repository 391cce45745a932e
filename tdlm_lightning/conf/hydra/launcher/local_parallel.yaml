# Sweep points in parallel on one machine through joblib:
# `python train.py -m hydra/launcher=local_parallel experiment=<preset>_cpu`.
# Each job runs in its own process; give each one core (OMP_NUM_THREADS=1 in the environment),
# since torch's default of one thread per core oversubscribes the CPU when jobs run side by side.
defaults:
  - joblib

n_jobs: 2                 # parallel jobs (the cores you can spare)
backend: loky             # separate processes (a crash of one job does not kill the others)
