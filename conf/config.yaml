# hybridq primary config: `python -m hybridq.train env=dynamic35 agent=hybrid`.
# Schema: hybridq/config/schema.py (dataclass `Config`, stored as `config_schema`). Every key below, and
# every key of the env/agent/experiment files, is checked against it at compose time: a wrong key
# or a wrong type fails before any work starts. Report runs: `experiment=report_static35_q` etc.
defaults:
  - config_schema        # the structured schema first: everything below merges into it
  - env: dynamic35       # conf/env/*.yaml: map, start/goal, movers, regions
  - agent: hybrid        # conf/agent/*.yaml: q | hybrid | regions
  - _self_               # this file's values (before experiment, so experiments can override them)
  - experiment: null     # conf/experiment/*.yaml (`# @package _global_`): last word on everything

seed: 0                  # RNG seed: same seed, same results (spec §7); in [-2**63, 2**64 - 1000004]
num_envs: 256            # envs stepped together as one batch (at most agent.episodes: clamped)
num_threads: 1           # torch.set_num_threads; > 1: the fused kernels run in parallel at num_envs >= 1024
backend: fused           # training tick: fused (one compiled loop over envs, numba) | torch; same numbers
log_every: 100           # episodes between logging points (TensorBoard, q_delta)
checkpoint_every: 1000   # episodes between checkpoints
checkpoint_min_seconds: 1.0  # and at least this much training time between two of them (0: none skipped)
eval_episodes: 200       # greedy evaluation episodes after training
eval_every: 1000         # episodes between greedy evaluations during training (eval/* in TensorBoard); 0: none
periodic_eval_episodes: 200  # greedy episodes of each evaluation during training (own mover phases)
# The greedy policy of a position-free table swings as it trains (README, Crowds: one run's
# evaluations went 0.94, 0.94, 0.24): the run keeps the table of its best periodic evaluation
# (success, then collisions, then steps), and stops once that one was perfect (every episode a
# success) and `settle_evals` of them in a row since beat it not; eval.json says how many
# episodes ran, why it stopped, and which table it kept.
keep_best: true
settle_evals: 3          # 0: always run agent.episodes
resume: null             # a run folder (or its q_table.pt) to continue from, in that folder
progress_bar: true       # tqdm bar on the terminal
plots: true              # write plots/ (reward, steps, Q-change, epsilon, outcomes, route) at the end
objective: success_rate  # the eval metric main() returns (for Hydra sweepers): success_rate,
                         # collision_rate, timeout_rate, mean_steps, mean_return, optimality_ratio

hydra:
  run:
    # one run folder per single run; microseconds: two runs started together get two folders
    # (and a folder in use is locked: a second run on it is refused)
    dir: outputs/${now:%Y-%m-%d}/${now:%H-%M-%S-%f}
  sweep:
    dir: multirun/${now:%Y-%m-%d}/${now:%H-%M-%S-%f}   # one folder per multirun...
    subdir: ${hydra.job.num}                           # ...with one subfolder per job
  help:
    app_name: hybridq.train
    header: |-
      hybridq-train (or python -m hybridq.train) [key=value ...] [-m for a sweep]

      Trains a tabular Q-table for a robot on batched grid worlds (q, or the A*-guided hybrid,
      or the corridor regions agent), evaluates it greedily and writes the records (tb/,
      episodes.csv, curves.csv, q_table.pt, eval.json, plots/) into outputs/DATE/TIME/.
      Examples:
        python -m hybridq.train env=dynamic35 agent=hybrid
        python -m hybridq.train env=static8 agent=q seed=3 agent.alpha=0.2 agent.episodes=5000
        python -m hybridq.train experiment=report_static35_q
        python -m hybridq.train resume=outputs/DATE/TIME
        python -m hybridq.train -m env=static8,static35 agent=q,hybrid seed=0,1,2
    footer: |-
      Keys and types are checked against hybridq/config/schema.py before any work starts.
      See README.md for the envs, agents, records and what the errors mean.
    template: |-
      ${hydra.help.header}

      == Config groups (group=option) ==
      $APP_CONFIG_GROUPS
      == Config (override any key: foo.bar=value) ==
      $CONFIG
      ${hydra.help.footer}
  job:
    chdir: false         # stay in the launch directory; run files go to the run folder
