# hybrid: the report's A*-guided Q-learning, Part 2 "heuristic based action" (sections 3.7-3.8,
# Algorithm 3; results 4.3), with measured changes. spec §1, 5, 7.
# Decision per tick: if a mover is in sensor range (max(sensors) >= danger_threshold, mover
#          readings only) where it can reach the cell the guidance moves into (danger_source:
#          threats; for a step ahead also where mover_ahead says it collides or may),
#          epsilon-greedy on the Q-table; else the guidance: on the A* path the
#          action toward the next node, off it the free_space rule; on maps with movers, never a
#          blind move (blind_moves). Every tick, guided or not, updates the table.
# State:   sensors x guide_move (the guidance's move, relative) x lane_ahead x lane_here (the
#          cell ahead / the robot's cell on a lane: none, across, along) x mover_ahead (a
#          one-tick prediction: moving forward collides / movers near but clear / none / may
#          collide, the last only where movers draw): 6,912 states (9,216 where movers draw),
#          position-free and heading-free (spec §5), so one table serves any map.
#          The report's state (heading x sensors x prev_sensors x goal_direction x progress)
#          stays in experiment=report_*_hybrid.
# Actions: relative5: forward, backward, turn_left, turn_right (turn and move), wait (spec §4).
# Rewards: shaped: step -1 + d(s) - gamma d(s') (d = BFS steps to the goal), collision
#          -(max_steps + 1) with no shaping term (hybridq/learning/rewards.py). The report's area rewards
#          make an early crash cheaper than a long route; they stay in experiment=report_*.
# Measured with these defaults (10000 episodes, seeds 0/1/2, 200 greedy episodes): see the
#   README's results; every shipped map 100% with 0 collisions. Before mover_ahead, lane_here
#   and guide_move (heading x sensors x prev_sensors x path_heading x lane_ahead, 196,608
#   states) the in-map results were as good, but a table trained on generated worlds met
#   never-visited states on other maps (36-100% of its decisions there) and failed on them
#   (python -m hybridq.transfer: dynamic35 53-95%, the Moving AI maze 3.5%).
name: hybrid             # which policy (q | hybrid | regions)
features: [sensors, guide_move, lane_ahead, lane_here, mover_ahead]  # see State above
actions: relative5       # relative5 | absolute6 (spec §4)
turn_moves: true         # turn_left/turn_right also move one cell in the new heading
reward: shaped           # unit | area | unit_guided | unit_safe | shaped (hybridq/learning/rewards.py)
alpha: 0.1               # learning rate (report: 0.1 in every table)
gamma: 0.99              # report: 1.0 (loops beside movers); 0.95: maze32 0-33% vs 47-52%
eps_start: 1.0           # report: 0.8 on maps with movers (null); dynamic35 seed 0: 93.5% vs 100%
eps_end: 0.05            # the report names no final epsilon for Part 2: 0.05 (spec §7)
episodes: 10000          # episodes of the epsilon decay and of training (report: N = 10000)
danger_threshold: 1      # max(sensors) >= this -> act from the Q-table (Algorithm 3: s(ps) >= 1)
# Which readings count as danger. The report: any (walls and machines too). Default: movers, i.e.
# only readings the known static map does not explain (a mover is the first thing a ray hits).
# Measured on dynamic35 (10000 episodes, seed 0, 200 greedy episodes): any -> 0% success, 100%
# collisions (the position-free table steers the whole route through the narrow aisles and
# learns to collide); movers -> 100% success, 0% collisions, 69.9 steps vs 64.8 optimal.
danger_source: threats
# Free-space rule: the report's is nearest_node (action of the nearest path node, Euclidean);
# rejoin takes a shortest route back to the nearest path node. Measured (seed 0, 200 greedy
# episodes): dynamic35 both 100% (69.9 vs 70.2 steps); dynamic5x16 rejoin 4.5% success / 0%
# collisions, nearest_node 9.5% / 6%. rejoin kept: it never steers into a wall. The report's
# rule stays runnable via experiment=report_*_hybrid.
free_space: rejoin
# Blind moves: a turn or step back enters a cell no sensor covers; on a mover's lane a mover may
# arrive there unseen (most collisions of the report's rule on Moving AI maps with movers).
# take: the report; table: the table decides there; avoid: the guidance takes the move of least
# lane-safe cost to go (hybridq/planning/lane_safe.py), so it crosses lanes facing them.
# Measured on movingai_empty8 (seed 0): take 90% success / 10% collisions; table 21.5% / 0%
# (shuttles); avoid 99.5% / 0.5%. check: as avoid, plus a shield (a move into a lane cell no
# sensor covers waits while a mover is beside that cell; a move into a known wall is replaced
# too), and a blind entry costs the guidance 12 steps instead of more than any detour. On a
# table trained on generated worlds only (seed 0), the Moving AI maze went 94.5% / 5.5% (walls
# hit by turns the sensors cannot see) -> 86% / 0% (a loop around a lane) -> 100% / 0%.
blind_moves: check
learn_guided: true       # guided ticks update the table too (Algorithm 3: false; then the
                         # guided cells' values never form and stepping back into one is free)
progress_bins: 4         # buckets of the progress ("distance completed") feature
