# A SLURM cluster through submitit: `python train.py -m hydra/launcher=slurm experiment=<preset>`.
# One sweep point = one array task on one GPU (or on K, see gpus_per_node). Adapt partition (and
# account / qos) to your site; every key can also be set on the command line, e.g.
# hydra.launcher.partition=gpu-long.
# All keys: hydra_plugins/hydra_submitit_launcher/config.py (SlurmQueueConf).
# Pass ckpt_path=last on the command line: a requeued task then continues from
# <job dir>/checkpoints/last.ckpt (saved every checkpoint.every_steps MD steps and on the SIGTERM
# SLURM sends before it pre-empts or kills a job), and a first start simply begins at t = 0.
defaults:
  - submitit_slurm

partition: gpu            # your GPU partition (sinfo -s lists them)
account: null             # --account, where your site requires one
qos: null
gpus_per_node: 1          # = trainer.devices: K GPUs share a run's replicas (docs/multi_gpu.md)
tasks_per_node: 1         # = trainer.devices: one process per GPU, started by srun
cpus_per_task: 4          # data loading is trivial; a few cores for Python and the figures
mem_gb: 16
timeout_min: 1440         # a paper-scale run is 5.5e7 MD steps: check steps_per_second in a
                          # short test run (run.json) and size this with a margin
array_parallelism: 16     # at most this many sweep points run at once
max_num_timeout: 3        # requeue a timed-out or pre-empted task up to 3 times; with
                          # ckpt_path=last (see below) it resumes from its last checkpoint
setup:                    # shell lines run before the job, e.g. the environment
  - export OMP_NUM_THREADS=${hydra.launcher.cpus_per_task}
# submitit's own logs (and the pickled jobs) go to ${hydra.sweep.dir}/.submitit/<job id>
