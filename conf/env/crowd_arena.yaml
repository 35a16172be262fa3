# crowd_arena: held-out crowd case: the Moving AI arena (49x49, open), 19 movers of all three designs.
# Description: made by `python -m hybridq.crowds` (hybridq/crowds.py, case 'arena'); a route of 70
#   steps (4-connected A*) with formations on it (6 long, 4 pack, 3 head_on: hybridq/world/formations.py),
#   18 shuttles. No default was tuned on it (README, Crowds).
# Movers: mover_phase random (a random cell of the patrol and direction at every reset).
# Termination: collision or goal -> terminated; max_steps -> truncated.
# Agents: hybrid.
name: crowd_arena
map: movingai/arena
scen: null
start: [37, 2]
goal: [1, 36]
movers:
  - {cell: [39, 9], axis: v, direction: 1, patrol: [31, 43]}
  - {cell: [38, 14], axis: v, direction: 1, patrol: [35, 41]}
  - {cell: [39, 15], axis: v, direction: -1, patrol: [35, 41]}
  - {cell: [37, 19], axis: h, direction: -1, patrol: [19, 26]}
  - {cell: [35, 27], axis: v, direction: 1, patrol: [31, 43]}
  - {cell: [39, 28], axis: v, direction: -1, patrol: [35, 39]}
  - {cell: [38, 29], axis: v, direction: 1, patrol: [35, 39]}
  - {cell: [37, 32], axis: v, direction: -1, patrol: [35, 43]}
  - {cell: [35, 36], axis: v, direction: 1, patrol: [32, 36]}
  - {cell: [31, 38], axis: h, direction: -1, patrol: [35, 39]}
  - {cell: [30, 38], axis: h, direction: 1, patrol: [35, 39]}
  - {cell: [28, 38], axis: h, direction: -1, patrol: [30, 42]}
  - {cell: [23, 42], axis: h, direction: 1, patrol: [30, 42]}
  - {cell: [18, 36], axis: h, direction: 1, patrol: [35, 38]}
  - {cell: [17, 35], axis: h, direction: -1, patrol: [35, 38]}
  - {cell: [16, 36], axis: h, direction: 1, patrol: [35, 38]}
  - {cell: [12, 36], axis: v, direction: -1, patrol: [12, 14]}
  - {cell: [10, 32], axis: h, direction: 1, patrol: [30, 42]}
regions: []
start_heading: 0
max_steps: 400          # 4x the route (4*H*W would be long)
collision_ends_episode: true
mover_phase: random
