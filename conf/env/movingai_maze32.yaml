# movingai_maze32: the Moving AI benchmark map maze-32-32-2 (a 32x32 maze with 2-cell-wide corridors) with movers across its routes.
# Description: 2 start/goal pair(s) from maze-32-32-2-even-1.scen (lines [122, 199], the longest routes of
#   the file), trained together; map and .scen ship in hybridq/maps/movingai (source, citation:
#   its README). 3 shuttles cross each pair's A* route (hybridq.world.generator.movers_across_route:
#   perpendicular to the route where they cross it, up to 3 cells each way); every mover is
#   present in every scenario.
# Movers: 6; mover_phase random (a random cell of the patrol and direction at every reset).
# Termination: collision or goal -> terminated; max_steps (null: 4*H*W) -> truncated.
# Agents: hybrid (and q for comparison). Any other Moving AI map runs the same way:
#   env=movingai env.map=PATH.map env.scen=PATH.scen env.scen_lines=[...] env.movers=[...]
name: movingai_maze32
map: movingai/maze-32-32-2
scen: movingai/maze-32-32-2-even-1.scen
scen_lines: [122, 199]
start: null
goal: null
movers:
  - {cell: [11, 11], axis: v, direction: 1, patrol: [10, 11]}
  - {cell: [16, 9], axis: v, direction: 1, patrol: [16, 17]}
  - {cell: [25, 14], axis: v, direction: -1, patrol: [22, 26]}
  - {cell: [28, 17], axis: h, direction: -1, patrol: [16, 17]}
  - {cell: [17, 5], axis: h, direction: 1, patrol: [4, 8]}
  - {cell: [11, 5], axis: v, direction: -1, patrol: [10, 11]}
regions: []
start_heading: 0
max_steps: null          # null -> 4*H*W
collision_ends_episode: true
mover_phase: random      # random | fixed
