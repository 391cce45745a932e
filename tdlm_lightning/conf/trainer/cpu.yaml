accelerator: cpu
devices: 1
enable_progress_bar: true
cuda_graph_steps: 0       # CUDA graphs need a GPU
