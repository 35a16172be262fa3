# static35: the factory floor, 35x35 (report Part 2.2, section 4.3.4; spec §9).
# Description: outer wall, three production lines of machines with one bay each on the shortest
#   routes (plus detour bays), smaller machines in the aisles; start (33, 1) bottom-left, goal
#   (1, 33) top-right; shortest route 64 steps. Map: hybridq/maps/static35.map.
# Movers: none (dynamic35 is this floor with 6 movers).
# Termination: collision or goal -> terminated; max_steps (null: 4*H*W = 4900) -> truncated.
# Agents: q vs hybrid (experiment=report_static35_q / report_static35_hybrid).
name: static35
map: static35
scen: null
scen_lines: [0]
start: null
goal: null
movers: []
regions: []
start_heading: 0         # east: the first step along the bottom aisle
max_steps: null          # null -> 4*H*W
collision_ends_episode: true
mover_phase: random      # random | fixed
