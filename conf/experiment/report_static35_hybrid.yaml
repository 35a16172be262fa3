# @package _global_
# Report table 4.4: Part B.2, modified (hybrid) Q-learning on the 35x35 static grid (section
# 4.3.6). The text speaks of "minimum exploration" (fig. 4.10), but table 4.4 says initial epsilon
# 1.
# Values written out in full (not taken from conf/agent defaults) so that this file stays
# the report's setting if a default changes; tests/test_config.py checks them against the
# table. Epsilon: eps(n) = eps_start * (eps_end/eps_start)^(n/episodes) (report eq. 3.1).
# Run: python -m hybridq.train experiment=report_static35_hybrid
defaults:
  - override /env: static35
  - override /agent: hybrid
  - _self_

agent:
  name: hybrid
  # report Part 2 state (3.7.4)
  features: [heading, sensors, prev_sensors, goal_direction, progress]
  actions: relative5      # spec §4
  turn_moves: true        # report 3.7.3: "the orientation changes as it moves"
  # preferred 0, default -(H*W)+occupied, obstacle -(H*W), goal 0 (table 4.4)
  reward: area
  alpha: 0.1              # table 4.4: learning rate 0.1
  gamma: 1.0              # the report has no discount
  eps_start: 1.0          # table 4.4: initial epsilon 1
  eps_end: 0.05           # the report names no final epsilon here: 0.05 (spec §7)
  episodes: 10000         # table 4.4: N = 10000
  danger_threshold: 1     # Algorithm 3: s(ps) >= 1 -> Q-table
  danger_source: any      # Algorithm 3: every reading counts (walls, machines, movers)
  free_space: nearest_node  # report 3.7.6: action of the nearest path node (Euclidean)
  learn_guided: false     # Algorithm 3: guided ticks get reward 0, no update
  blind_moves: take       # the report follows the path wherever it turns
  progress_bins: 4        # the report names no bin count for "distance completed"
