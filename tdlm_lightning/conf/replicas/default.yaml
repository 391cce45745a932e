n_samples: 2       # N_s independent initial conditions
n_replicas: 1      # N_r replicas per sample spawned at t_w (1: no spawn)
t_w: null          # MD time of the spawn
velocities: maxwell  # replicas' velocities at t_w: maxwell (fresh at kT, the paper's) or inherit (the sample's)
