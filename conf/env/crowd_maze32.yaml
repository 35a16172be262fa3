# crowd_maze32: held-out crowd case: the Moving AI maze-32-32-2 (corridors 2 wide), all three designs.
# Description: made by `python -m hybridq.crowds` (hybridq/crowds.py, case 'maze32'); a route of 90
#   steps (4-connected A*) with formations on it (3 pack, 2 head_on, 2 long: hybridq/world/formations.py),
#   10 shuttles. No default was tuned on it (README, Crowds).
# Movers: mover_phase random (a random cell of the patrol and direction at every reset).
# Termination: collision or goal -> terminated; max_steps -> truncated.
# Agents: hybrid.
name: crowd_maze32
map: movingai/maze-32-32-2
scen: null
start: [16, 26]
goal: [2, 22]
movers:
  - {cell: [14, 17], axis: v, direction: -1, patrol: [13, 16]}
  - {cell: [14, 16], axis: v, direction: 1, patrol: [13, 16]}
  - {cell: [25, 13], axis: v, direction: -1, patrol: [23, 25]}
  - {cell: [23, 9], axis: h, direction: 1, patrol: [4, 11]}
  - {cell: [14, 8], axis: h, direction: 1, patrol: [7, 13]}
  - {cell: [13, 13], axis: h, direction: -1, patrol: [7, 13]}
  - {cell: [13, 3], axis: h, direction: -1, patrol: [2, 6]}
  - {cell: [9, 13], axis: v, direction: -1, patrol: [7, 11]}
  - {cell: [20, 4], axis: h, direction: -1, patrol: [1, 5]}
  - {cell: [19, 4], axis: h, direction: -1, patrol: [1, 5]}
regions: []
start_heading: 0
max_steps: 400          # 4x the route (4*H*W would be long)
collision_ends_episode: true
mover_phase: random
