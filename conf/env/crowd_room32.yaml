# crowd_room32: held-out crowd case: the Moving AI room-32-32-4, head-on movers in the rooms.
# Description: made by `python -m hybridq.crowds` (hybridq/crowds.py, case 'room32'); a route of 60
#   steps (4-connected A*) with formations on it (6 head_on: hybridq/world/formations.py),
#   6 shuttles. No default was tuned on it (README, Crowds).
# Movers: mover_phase random (a random cell of the patrol and direction at every reset).
# Termination: collision or goal -> terminated; max_steps -> truncated.
# Agents: hybrid.
name: crowd_room32
map: movingai/room-32-32-4
scen: null
start: [30, 30]
goal: [1, 1]
movers:
  - {cell: [23, 29], axis: h, direction: -1, patrol: [27, 29]}
  - {cell: [18, 26], axis: h, direction: 1, patrol: [23, 26]}
  - {cell: [17, 19], axis: h, direction: -1, patrol: [18, 20]}
  - {cell: [14, 15], axis: h, direction: -1, patrol: [13, 15]}
  - {cell: [11, 9], axis: v, direction: -1, patrol: [9, 12]}
  - {cell: [6, 6], axis: v, direction: 1, patrol: [6, 8]}
regions: []
start_heading: 0
max_steps: 400          # 4x the route (4*H*W would be long)
collision_ends_episode: true
mover_phase: random
