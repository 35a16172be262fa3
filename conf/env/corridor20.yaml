# corridor20: the L-shaped hospital corridor, 20x20 (report Part 1, section 4.2; spec §9).
# Description: walls except an L of corridor 5 wide; start (18, 3) at the bottom of the vertical
#   leg R1 (action up), goal (3, 18) at the far right end of the horizontal leg R2 (action right).
#   Shortest route 30 steps. Map: hybridq/maps/corridor20.map.
# Movers: one vertical in R1 (col 3, rows 7-13), one horizontal in R2 (row 3, cols 8-15), both
#   on the robot's straight route; the corridor is wide enough to step aside.
# Termination: collision or goal -> terminated; max_steps (null: 4*H*W = 1600) -> truncated.
# Agent: regions (python -m hybridq.train env=corridor20 agent=regions).
name: corridor20
map: corridor20
scen: null
scen_lines: [0]
start: null
goal: null
movers:
  - {cell: [10, 3], axis: v, direction: 1, patrol: [7, 13]}    # R1: on the route up col 3
  - {cell: [3, 12], axis: h, direction: -1, patrol: [8, 15]}   # R2: on the route along row 3
regions:                                                       # cover every free cell, no overlap
  - {rows: [4, 18], cols: [1, 5], action: up}       # R1: the vertical leg below row 4
  - {rows: [1, 3], cols: [1, 18], action: right}    # R2: the horizontal leg down to row 3...
  - {rows: [4, 5], cols: [6, 18], action: right}    # R2: ...and its rows 4-5 right of the corner
start_heading: 1         # north: the first step is up R1
max_steps: null          # null -> 4*H*W
collision_ends_episode: true
mover_phase: random      # random | fixed
