# The network: L layers, hidden width N, N0 inputs, N_L outputs.
width: 10          # N
depth: 10          # L (L-1 hidden layers)
n_input: null      # N0 (null: 784 MNIST pixels, N for random inputs)
n_output: null     # N_L (null: 2 MNIST digit labels, N for random or teacher labels)
forces: analytic   # analytic | autograd (the reference)
dtype: float32     # float32 | float64
backend: auto      # auto | torch | native: what runs the forces and the Langevin update
