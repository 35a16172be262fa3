# dynamic5x16: the simple dynamic grid world, a 5x16 corridor (report Part 2.3, section 4.3.7;
#   spec §9).
# Description: no static obstacles; start (2, 0) at the left end, goal (2, 15) at the right end;
#   shortest route 15 steps. Map: hybridq/maps/dynamic5x16.map.
# Movers: three vertical shuttles across the full corridor height (columns 4, 8, 12; rows 0-4);
#   each is a cut, so the robot must time (or wait for) every crossing.
# Termination: collision or goal -> terminated; max_steps (null: 4*H*W = 320) -> truncated.
# Agents: q vs hybrid (experiment=report_dynamic5x16_q / report_dynamic5x16_hybrid).
name: dynamic5x16
map: dynamic5x16
scen: null
scen_lines: [0]
start: null
goal: null
movers:
  - {cell: [0, 4], axis: v, direction: 1, patrol: [0, 4]}
  - {cell: [4, 8], axis: v, direction: -1, patrol: [0, 4]}
  - {cell: [2, 12], axis: v, direction: 1, patrol: [0, 4]}
regions: []
start_heading: 0         # east, along the corridor
max_steps: null          # null -> 4*H*W
collision_ends_episode: true
mover_phase: random      # random | fixed
