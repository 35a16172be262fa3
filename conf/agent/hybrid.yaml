# hybrid: the report's A*-guided Q-learning, Part 2 "heuristic based action" (sections 3.7-3.8,
# Algorithm 3; results 4.3). spec §1, 5, 7.
# Decision per tick: if max(sensors) >= danger_threshold, epsilon-greedy on the Q-table; else on
#          the A* path, the action toward the next path node; else (free space) the free_space
#          rule. Guided ticks earn the `guided` reward and do not update the table (learn_guided).
# State:   heading (4) x sensors (4^3) x prev_sensors (4^3) x goal_direction (8) x progress
#          (progress_bins): the report's Part 2 state, position-free (spec §5).
# Actions: relative5: forward, backward, turn_left, turn_right (turn and move), wait (spec §4).
# Rewards: area: step -(H*W) + occupied, collision -(H*W), goal 0, guided 0 (tables 4.4, 4.6, 4.7;
#          spec §6). Table 4.3 (8x8 map) used unit_guided instead: experiment=report_static8_hybrid.
# Epsilon: eps_start null = 1.0, or 0.8 on maps with movers (tables 4.6-4.7); eps_end 0.05.
name: hybrid             # which policy (q | hybrid | regions)
features: [heading, sensors, prev_sensors, goal_direction, progress]  # report Part 2 state (spec §5)
actions: relative5       # relative5 | absolute6 (spec §4)
turn_moves: true         # turn_left/turn_right also move one cell in the new heading
reward: area             # unit | area | unit_guided (spec §6)
alpha: 0.1               # learning rate (report: 0.1 in every table)
gamma: 1.0               # discount; the report has none
eps_start: null          # null: 1.0, or 0.8 when the env has movers (spec §7)
eps_end: 0.05            # the report names no final epsilon for Part 2: 0.05 (spec §7)
episodes: 10000          # episodes of the epsilon decay and of training (report: N = 10000)
danger_threshold: 1      # max(sensors) >= this -> act from the Q-table (Algorithm 3: s(ps) >= 1)
# Which readings count as danger. The report: any (walls and machines too). Default: movers, i.e.
# only readings the known static map does not explain (a mover is the first thing a ray hits).
# Measured on dynamic35 (10000 episodes, seed 0, 200 greedy episodes): any -> 0% success, 100%
# collisions (the position-free table steers the whole route through the narrow aisles and
# learns to collide); movers -> 100% success, 0% collisions, 69.9 steps vs 64.8 optimal.
danger_source: movers
# Free-space rule: the report's is nearest_node (action of the nearest path node, Euclidean);
# rejoin takes a shortest route back to the nearest path node. Measured (seed 0, 200 greedy
# episodes): dynamic35 both 100% (69.9 vs 70.2 steps); dynamic5x16 rejoin 4.5% success / 0%
# collisions, nearest_node 9.5% / 6%. rejoin kept: it never steers into a wall. The report's
# rule stays runnable via experiment=report_*_hybrid.
free_space: rejoin
learn_guided: false      # guided ticks do not update the table (Algorithm 3)
progress_bins: 4         # buckets of the progress ("distance completed") feature
