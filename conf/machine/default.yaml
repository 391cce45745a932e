# The network: L layers, hidden width N, N0 inputs, N_L outputs.
width: 10          # N
depth: 10          # L (L-1 hidden layers)
n_input: 784       # N0
n_output: 2        # N_L
forces: analytic   # analytic | autograd (the reference)
dtype: float32     # float32 | float64
backend: auto      # auto | torch | native: what runs the forces and the Langevin update
