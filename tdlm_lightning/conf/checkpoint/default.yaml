every_steps: 10000   # MD steps between checkpoints (0: only at the end and on SIGTERM/SIGUSR1)
on_signal: true      # save and stop on SIGTERM/SIGUSR1 (what SLURM sends before pre-emption)
