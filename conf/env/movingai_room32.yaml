# movingai_room32: the Moving AI benchmark map room-32-32-4 (a 32x32 grid of 4x4 rooms joined by doors) with movers across its routes.
# Description: 2 start/goal pair(s) from room-32-32-4-even-1.scen (lines [95, 80], the longest routes of
#   the file), trained together; map and .scen ship in hybridq/maps/movingai (source, citation:
#   its README). 3 shuttles cross each pair's A* route (hybridq.world.generator.movers_across_route:
#   perpendicular to the route where they cross it, up to 3 cells each way); every mover is
#   present in every scenario.
# Movers: 6; mover_phase random (a random cell of the patrol and direction at every reset).
# Termination: collision or goal -> terminated; max_steps (null: 4*H*W) -> truncated.
# Agents: hybrid (and q for comparison). Any other Moving AI map runs the same way:
#   env=movingai env.map=PATH.map env.scen=PATH.scen env.scen_lines=[...] env.movers=[...]
name: movingai_room32
map: movingai/room-32-32-4
scen: movingai/room-32-32-4-even-1.scen
scen_lines: [95, 80]
start: null
goal: null
movers:
  - {cell: [17, 22], axis: h, direction: -1, patrol: [19, 23]}
  - {cell: [9, 18], axis: h, direction: 1, patrol: [15, 19]}
  - {cell: [30, 15], axis: h, direction: -1, patrol: [13, 15]}
  - {cell: [17, 27], axis: h, direction: 1, patrol: [25, 27]}
  - {cell: [9, 23], axis: v, direction: 1, patrol: [6, 11]}
  - {cell: [29, 27], axis: h, direction: 1, patrol: [25, 27]}
regions: []
start_heading: 0
max_steps: null          # null -> 4*H*W
collision_ends_episode: true
mover_phase: random      # random | fixed
