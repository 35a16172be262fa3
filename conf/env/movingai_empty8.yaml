# movingai_empty8: the Moving AI benchmark map empty-8-8 (an open 8x8 room (no obstacles)) with movers across its routes.
# Description: 1 start/goal pair(s) from empty-8-8-even-1.scen (lines [3], the longest routes of
#   the file), trained together; map and .scen ship in hybridq/maps/movingai (source, citation:
#   its README). 3 shuttles cross each pair's A* route (hybridq.world.generator.movers_across_route:
#   perpendicular to the route where they cross it, up to 3 cells each way); every mover is
#   present in every scenario.
# Movers: 3; mover_phase random (a random cell of the patrol and direction at every reset).
# Termination: collision or goal -> terminated; max_steps (null: 4*H*W) -> truncated.
# Agents: hybrid (and q for comparison). Any other Moving AI map runs the same way:
#   env=movingai env.map=PATH.map env.scen=PATH.scen env.scen_lines=[...] env.movers=[...]
name: movingai_empty8
map: movingai/empty-8-8
scen: movingai/empty-8-8-even-1.scen
scen_lines: [3]
start: null
goal: null
movers:
  - {cell: [5, 2], axis: v, direction: 1, patrol: [2, 7]}
  - {cell: [5, 3], axis: v, direction: -1, patrol: [2, 7]}
  - {cell: [5, 5], axis: v, direction: -1, patrol: [2, 7]}
regions: []
start_heading: 0
max_steps: null          # null -> 4*H*W
collision_ends_episode: true
mover_phase: random      # random | fixed
