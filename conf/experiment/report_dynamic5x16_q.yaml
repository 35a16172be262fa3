# @package _global_
# Report table 4.5: Part B.3, simple Q-learning on the 5x16 dynamic grid, 3 vertical movers
# (4.3.7).
# Values written out in full (not taken from conf/agent defaults) so that this file stays
# the report's setting if a default changes; tests/test_config.py checks them against the
# table. Epsilon: eps(n) = eps_start * (eps_end/eps_start)^(n/episodes) (report eq. 3.1).
# Run: python -m hybridq.train experiment=report_dynamic5x16_q
defaults:
  - override /env: dynamic5x16
  - override /agent: q
  - _self_

agent:
  name: q
  features: [position, heading, sensors]  # the report names none for simple Q: spec §5
  actions: relative5      # spec §4
  turn_moves: true        # report 3.7.3: "the orientation changes as it moves"
  reward: unit            # default -1, obstacle -10, goal +20 (table 4.5)
  alpha: 0.1              # table 4.5: learning rate 0.1
  gamma: 1.0              # the report has no discount
  eps_start: 1.0          # table 4.5: initial epsilon 1
  eps_end: 0.05           # the report names no final epsilon here: 0.05 (spec §7)
  episodes: 10000         # table 4.5: N = 10000
