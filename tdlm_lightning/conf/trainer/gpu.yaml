accelerator: gpu
devices: 1
enable_progress_bar: true
cuda_graph_steps: 100     # replay blocks of 100 MD steps from one CUDA graph (checked against eager first; 0: off)
