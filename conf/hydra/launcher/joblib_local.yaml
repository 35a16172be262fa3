# Parallel jobs on this machine: `python -m hybridq.train -m hydra/launcher=joblib_local ...`
# Hydra's joblib launcher (extra `joblib`: pip install 'hybridq[joblib]') with the job count capped
# so that n_jobs x num_threads does not exceed the cores. Each job calls
# torch.set_num_threads(num_threads) (default 1; this file cannot change it: launcher configs live
# under `hydra.launcher`). Rule: n_jobs * num_threads <= nproc; on a 2-core machine n_jobs=2, on
# 16 cores e.g. `hydra.launcher.n_jobs=8 num_threads=2`.
defaults:
  - joblib               # hydra_plugins.hydra_joblib_launcher (loky worker processes)
  - _self_

n_jobs: 2                # concurrent jobs (worker processes); -1 would use one per core
