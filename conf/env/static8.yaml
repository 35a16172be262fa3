# static8: a small static grid world, 8x8 (report Part 2.1, section 4.3.1; spec §9).
# Description: start (0, 0), goal (7, 7); walls in column 3 (rows 0-2) and column 6 (rows 2-7)
#   force a detour: shortest route 18 steps against a Manhattan distance of 14.
#   Map: hybridq/maps/static8.map.
# Movers: none.
# Termination: collision or goal -> terminated; max_steps (null: 4*H*W = 256) -> truncated.
# Agents: q vs hybrid (experiment=report_static8_q / report_static8_hybrid).
name: static8
map: static8
scen: null
scen_lines: [0]
start: null
goal: null
movers: []
regions: []
start_heading: 0         # east: the first step of a shortest route (so is south)
max_steps: null          # null -> 4*H*W
collision_ends_episode: true
mover_phase: random      # random | fixed
