# The network: L layers, hidden width N, N0 inputs, N_L outputs.
width: 10          # N
depth: 10          # L (L-1 hidden layers)
n_input: null      # N0 (null: 784 MNIST pixels, N for random inputs)
n_output: null     # N_L (null: 2 MNIST digit labels, N for random or teacher labels)
forces: analytic   # the closed form (autograd: the reference)
dtype: float32     # of the state
backend: auto      # what runs the forces and the Langevin update (choices: docs/configuration.md)
