# crowd_rooms64: held-out crowd case: 64x64 rooms, 12 movers in packs.
# Description: made by `python -m hybridq.crowds` (hybridq/crowds.py, case 'rooms64'); a route of 110
#   steps (4-connected A*) with formations on it (6 pack: hybridq/world/formations.py),
#   12 shuttles. No default was tuned on it (README, Crowds).
# Movers: mover_phase random (a random cell of the patrol and direction at every reset).
# Termination: collision or goal -> terminated; max_steps -> truncated.
# Agents: hybrid.
name: crowd_rooms64
map: crowds/rooms64
scen: null
start: [5, 9]
goal: [58, 62]
movers:
  - {cell: [11, 19], axis: v, direction: 1, patrol: [7, 11]}
  - {cell: [11, 20], axis: v, direction: -1, patrol: [7, 11]}
  - {cell: [9, 33], axis: v, direction: -1, patrol: [8, 11]}
  - {cell: [10, 34], axis: v, direction: 1, patrol: [8, 11]}
  - {cell: [16, 37], axis: h, direction: -1, patrol: [37, 40]}
  - {cell: [17, 40], axis: h, direction: -1, patrol: [37, 40]}
  - {cell: [35, 44], axis: v, direction: -1, patrol: [31, 35]}
  - {cell: [34, 45], axis: v, direction: 1, patrol: [31, 35]}
  - {cell: [40, 48], axis: h, direction: 1, patrol: [47, 50]}
  - {cell: [41, 48], axis: h, direction: 1, patrol: [47, 50]}
  - {cell: [49, 54], axis: v, direction: -1, patrol: [49, 52]}
  - {cell: [51, 55], axis: v, direction: -1, patrol: [49, 52]}
regions: []
start_heading: 0
max_steps: 440          # 4x the route (4*H*W would be long)
collision_ends_episode: true
mover_phase: random
