# hybridq-tune search space (not a train config group): `hybridq-tune conf/tune/hybrid.yaml --trials 20`.
# The hybrid on dynamic35 with a short budget (500 episodes, where the defaults reach 90%
# greedy success at about episode 500), so that settings which learn slower score lower.
study: hybrid-dynamic35         # outputs/tune/hybrid-dynamic35/: study.db, trial-NNNN/, summary.txt
overrides:                      # every trial's train overrides (more on the command line)
  - env=dynamic35
  - agent=hybrid
  - agent.episodes=500
  - eval_every=100              # the periodic greedy evaluations the pruner reads
  - periodic_eval_episodes=50
sampler: {name: tpe}            # tpe | random (and the sampler's keyword arguments)
pruner: {name: median, n_startup_trials: 4, n_warmup_steps: 100}  # steps: episodes done
params:                         # train config key: its distribution
  agent.alpha: {type: float, low: 0.02, high: 1.0, log: true}
  agent.gamma: {type: float, low: 0.8, high: 0.999}
  agent.eps_start: {type: float, low: 0.2, high: 1.0}
  agent.eps_end: {type: float, low: 0.0, high: 0.2}
  agent.learn_guided: {type: categorical, choices: [true, false]}
