# SLURM cluster: `python -m hybridq.train -m hydra/launcher=slurm hydra.launcher.partition=NAME ...`
# Hydra's submitit launcher (extra `submitit`: pip install -e '.[submitit]'), one SLURM array task per
# job, submitted from the login node; each task writes its usual job folder under the sweep dir
# (multirun/DATE/TIME/N), submitit's own logs go to multirun/DATE/TIME/.submitit/. Every key
# below can be overridden as `hydra.launcher.KEY=VALUE`; all keys of submitit_slurm (qos, account,
# constraint, gres, additional_parameters, setup, ...) are available too. The same code path runs
# locally, without SLURM, as `hydra/launcher=submitit_local` (tests/test_sweep.py does that).
defaults:
  - submitit_slurm       # hydra_plugins.hydra_submitit_launcher (SlurmQueueConf)
  - _self_

partition: null          # SLURM partition (sbatch --partition); null: the cluster's default
timeout_min: 60          # wall-time limit per job in minutes (sbatch --time); 10000 episodes of
                         # static35 take minutes, not hours
cpus_per_task: ${num_threads}  # cores per job (sbatch --cpus-per-task), tied to torch threads
mem_gb: 4                # memory per job in GB (sbatch --mem); Q-tables are tens of MiB at most
array_parallelism: 64    # at most this many jobs of the array run at once
max_num_timeout: 0       # no requeue on timeout: a requeued job restarts from scratch (it does not
                         # pass resume=), so raise timeout_min instead
