# @package _global_
# Report table 4.1: Part A, manual setting regions: the 20x20 hospital corridor (section 4.2).
# Values written out in full (not taken from conf/agent defaults) so that this file stays
# the report's setting if a default changes; tests/test_config.py checks them against the
# table. Epsilon: eps(n) = eps_start * (eps_end/eps_start)^(n/episodes) (report eq. 3.1).
# Run: python -m hybridq.train experiment=report_corridor20_regions
defaults:
  - override /env: corridor20
  - override /agent: regions
  - _self_

agent:
  name: regions
  features: [position, heading, sensors, prev_sensors]  # report Part 1 state (3.6.4)
  actions: absolute6      # report 3.6.3: up/down/left/right/turn_left/turn_right
  turn_moves: true        # unused by absolute6
  reward: unit            # step -1, goal +20, obstacle -10 (table 4.1)
  alpha: 0.1              # table 4.1: learning rate 0.1
  gamma: 1.0              # the report has no discount
  eps_start: 1.0          # table 4.1: initial epsilon 1
  eps_end: 0.2            # table 4.1: final epsilon 0.2
  episodes: 5000          # table 4.1: N = 5000
  danger_threshold: 2     # Algorithm 2: s(ps) >= 2 -> Q-table
