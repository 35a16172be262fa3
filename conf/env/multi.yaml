# multi: the scenarios of several env configs, trained together with one table.
# Description: every scenario of every config in `members` (names of conf/env/ files), worlds
#   of different sizes in one batch; envs are spread over the scenarios in turn.
# Movers, termination: each member's own; max_steps (null: 4*H*W per scenario).
# Run: python -m hybridq.train env=multi 'env.members=[dynamic35,movingai_room32,generated]'
name: multi
map: multi
members: [dynamic5x16, dynamic35, movingai_room32, movingai_arena]
start_heading: 0
max_steps: null          # null -> 4*H*W per scenario
collision_ends_episode: true
mover_phase: random      # random | fixed
