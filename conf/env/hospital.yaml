# hospital: a ward's corridor with people in it (hybridq's own map; none of its movers is a
#   timetable).
# Description: 14x40: rooms above and below a corridor six cells wide (rows 4-9) with a
#   nurses' station (rows 6-7, cols 16-21) in its middle, passable two abreast on either side;
#   start (12, 1) in the bottom-left room, goal (1, 38) in the top-right one; shortest route
#   48 steps. Map: hybridq/maps/hospital.map.
# Movers: 5 people. Two walk the corridor's outer lanes (rows 4 and 9) end to end and stop
#   now and then (pausing: pause 0.3 and 0.2); two walk loops round the station on the ring
#   rows 5-8, cols 15-22 (one each way; the second stops now and then and walks every other
#   tick); one wanders the lobby by the goal room's door (random_walk in rows 5-8, cols 30-37).
#   The robot's prediction says "may collide" where a person's next cell is a draw.
# Action Space: the agent's (relative5 by default: forward, backward, turn_left, turn_right, wait).
# Rewards: the agent's scheme (shaped by default).
# Termination: collision or goal -> terminated; max_steps (null: 4*H*W = 2240) -> truncated.
#   eval.json's feasible_rate counts the episodes that had a collision-free route (the
#   hindsight search on the replayed trajectories), success_feasible the successes among them.
name: hospital
map: hospital
scen: null
scen_lines: [0]
start: null
goal: null
movers:
  - {kind: pausing, cell: [4, 10], axis: h, direction: 1, patrol: [1, 38], pause: 0.3}
  - {kind: pausing, cell: [9, 28], axis: h, direction: -1, patrol: [1, 38], pause: 0.2}
  - {kind: loop, cell: [5, 15], waypoints: [[5, 15], [5, 22], [8, 22], [8, 15]]}
  - {kind: loop, cell: [8, 22], waypoints: [[5, 15], [5, 22], [8, 22], [8, 15]], direction: -1, pause: 0.2, period: 2}
  - {kind: random_walk, cell: [6, 33], area: [5, 30, 8, 37]}
regions: []
start_heading: 0         # east
max_steps: null          # null -> 4*H*W
collision_ends_episode: true
mover_phase: random      # random | fixed
