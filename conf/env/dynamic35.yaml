# dynamic35: the complex dynamic grid world, 35x35 (report Part 2.4, section 4.3.10; spec §9).
# Description: the static35 floor (same machines, start (33, 1), goal (1, 33); shortest route
#   64 steps). Map: hybridq/maps/dynamic35.map.
# Movers: 6 (3 horizontal, 3 vertical); each patrol is a cut of the shortest routes, so the A*
#   path crosses all six: across bays A, B and the goal approach (h), across the bottom aisle
#   and the aisles between the lines (v).
# Termination: collision or goal -> terminated; max_steps (null: 4*H*W = 4900) -> truncated.
# Agents: hybrid, q for comparison (experiment=report_dynamic35_hybrid / report_dynamic35_q).
name: dynamic35
map: dynamic35
scen: null
scen_lines: [0]
start: null
goal: null
movers:
  - {cell: [27, 7], axis: h, direction: 1, patrol: [6, 9]}      # across bay A (line A)
  - {cell: [18, 18], axis: h, direction: -1, patrol: [16, 19]}  # across bay B (line B)
  - {cell: [4, 29], axis: h, direction: 1, patrol: [25, 33]}    # across the approach to G
  - {cell: [31, 4], axis: v, direction: -1, patrol: [29, 33]}   # across the bottom aisle
  - {cell: [22, 13], axis: v, direction: 1, patrol: [21, 24]}   # across aisle A-B
  - {cell: [12, 22], axis: v, direction: -1, patrol: [11, 14]}  # across aisle B-C
regions: []
start_heading: 0         # east: the first step along the bottom aisle
max_steps: null          # null -> 4*H*W
collision_ends_episode: true
mover_phase: random      # random | fixed
