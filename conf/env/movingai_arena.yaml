# movingai_arena: the Moving AI benchmark map arena (a 49x49 Dragon Age: Origins arena) with movers across its routes.
# Description: 2 start/goal pair(s) from arena.map.scen (lines [120, 124], the longest routes of
#   the file), trained together; map and .scen ship in hybridq/maps/movingai (source, citation:
#   its README). 3 shuttles cross each pair's A* route (hybridq.world.generator.movers_across_route:
#   perpendicular to the route where they cross it, up to 3 cells each way); every mover is
#   present in every scenario.
# Movers: 6; mover_phase random (a random cell of the patrol and direction at every reset).
# Termination: collision or goal -> terminated; max_steps (null: 4*H*W) -> truncated.
# Agents: hybrid (and q for comparison). Any other Moving AI map runs the same way:
#   env=movingai env.map=PATH.map env.scen=PATH.scen env.scen_lines=[...] env.movers=[...]
name: movingai_arena
map: movingai/arena
scen: movingai/arena.map.scen
scen_lines: [120, 124]
start: null
goal: null
movers:
  - {cell: [21, 42], axis: h, direction: -1, patrol: [39, 45]}
  - {cell: [10, 37], axis: v, direction: 1, patrol: [7, 13]}
  - {cell: [10, 22], axis: v, direction: 1, patrol: [7, 13]}
  - {cell: [45, 22], axis: v, direction: 1, patrol: [42, 45]}
  - {cell: [45, 38], axis: v, direction: 1, patrol: [42, 47]}
  - {cell: [31, 39], axis: h, direction: 1, patrol: [36, 42]}
regions: []
start_heading: 0
max_steps: null          # null -> 4*H*W
collision_ends_episode: true
mover_phase: random      # random | fixed
