# q: plain epsilon-greedy Q-learning, the report's "simple Q-learning" baseline (sections 4.3.3,
# 4.3.6, 4.3.7; Algorithm 1 action selection, no A* guidance). spec §1, 5, 7.
# State:   position (H*W) x heading (4) x sensors (4^3): the robot's cell, heading and the three
#          proximity readings (the report does not spell out this baseline's state; spec §5).
# Actions: relative5: forward, backward, turn_left, turn_right (turn and move), wait (spec §4).
# Rewards: unit: step -1, collision -10, goal +20 (tables 4.2, 4.5; spec §6).
# Epsilon decays geometrically from eps_start (null: 1.0) to eps_end over `episodes` (spec §7).
name: q                  # which policy (q | hybrid | regions)
features: [position, heading, sensors]  # state features, encoded mixed-radix (spec §5)
actions: relative5       # relative5 | absolute6 (spec §4)
turn_moves: true         # turn_left/turn_right also move one cell in the new heading
reward: unit_safe        # unit | area | unit_guided | unit_safe | shaped (hybridq/learning/rewards.py)
alpha: 0.1               # learning rate (report: 0.1 in every table)
gamma: 1.0               # discount; the report has none
eps_start: null          # null: 1.0 (tables 4.2, 4.5)
eps_end: 0.05            # the report names no final epsilon for Part 2: 0.05 (spec §7)
episodes: 10000          # episodes of the epsilon decay and of training (report: N = 10000)
danger_threshold: 1      # unused by q (it always acts from the table)
free_space: rejoin       # unused by q
learn_guided: false      # unused by q (it has no guided ticks)
progress_bins: 4         # buckets of the progress feature (unused unless listed in features)
