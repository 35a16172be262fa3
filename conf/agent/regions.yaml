# regions: the report's region-directed Q-learning in the hospital corridor, Part 1 "manually
# setting the regions" (section 3.6, Algorithm 2; results 4.2). spec §1, 5, 7.
# Decision per tick: if max(sensors) >= danger_threshold (1; the report's 2 reacts only to an
#          adjacent obstacle, too late to pass a mover), epsilon-greedy on the Q-table; else
#          the action of the env region the robot stands in (R1: up, R2: right; env.regions).
#          Every tick updates the table (Algorithm 2). Needs an env with regions (corridor20).
# State:   position (H*W) x heading (4) x sensors (4^3) x prev_sensors (4^3): section 3.6.4.
# Actions: absolute6: up, down, left, right (move and face that way), turn_left, turn_right (in
#          place) (section 3.6.3; spec §4).
# Rewards: shaped (step -1 + d(s) - gamma d(s'), collision -(max_steps + 1); hybridq/learning/rewards.py).
#          The report's table 4.1 (unit: step -1, collision -10, goal +20, gamma 1, threshold 2,
#          5000 episodes) stays runnable as experiment=report_corridor20_regions; there a crash
#          costs less than the route, and the table learns to crash.
# Measured (corridor20, seeds 0-2, 10000 episodes, 200 greedy episodes): 100% success, 0%
#   collisions, 32.5-32.7 steps vs 30 optimal. Threshold 2 or the report's unit rewards: 0%.
name: regions            # which policy (q | hybrid | regions)
features: [position, heading, sensors, prev_sensors]  # report Part 1 state (spec §5)
actions: absolute6       # relative5 | absolute6 (spec §4)
turn_moves: true         # unused by absolute6 (its turns are in place)
reward: shaped           # unit | area | unit_guided | unit_safe | shaped (hybridq/learning/rewards.py)
alpha: 0.1               # learning rate (table 4.1)
gamma: 0.95              # discount (the report has none: 1.0)
eps_start: null          # null: 1.0 (table 4.1)
eps_end: 0.2             # final epsilon (table 4.1)
episodes: 10000          # episodes of the epsilon decay and of training (table 4.1: N = 5000)
danger_threshold: 1      # max(sensors) >= this -> the Q-table (Algorithm 2: s(ps) >= 2; 2 passes no mover)
free_space: rejoin       # unused by regions
learn_guided: false      # unused by regions (every tick updates the table)
progress_bins: 4         # buckets of the progress feature (unused unless listed in features)
