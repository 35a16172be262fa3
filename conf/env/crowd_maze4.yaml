# crowd_maze4: held-out crowd case: a 32x32 maze with corridors 4 wide, 11 movers mostly in packs.
# Description: made by `python -m hybridq.crowds` (hybridq/crowds.py, case 'maze4'); a route of 70
#   steps (4-connected A*) with formations on it (4 pack, 1 head_on, 1 long: hybridq/world/formations.py),
#   12 shuttles. No default was tuned on it (README, Crowds).
# Movers: mover_phase random (a random cell of the patrol and direction at every reset).
# Termination: collision or goal -> terminated; max_steps -> truncated.
# Agents: hybrid.
name: crowd_maze4
map: crowds/maze4
scen: null
start: [1, 11]
goal: [21, 5]
movers:
  - {cell: [6, 16], axis: h, direction: -1, patrol: [16, 20]}
  - {cell: [7, 18], axis: h, direction: 1, patrol: [16, 20]}
  - {cell: [8, 18], axis: h, direction: -1, patrol: [16, 20]}
  - {cell: [12, 24], axis: h, direction: 1, patrol: [21, 24]}
  - {cell: [13, 24], axis: h, direction: -1, patrol: [21, 24]}
  - {cell: [18, 23], axis: v, direction: -1, patrol: [17, 19]}
  - {cell: [17, 24], axis: v, direction: 1, patrol: [17, 19]}
  - {cell: [17, 25], axis: v, direction: 1, patrol: [17, 19]}
  - {cell: [25, 28], axis: h, direction: -1, patrol: [26, 28]}
  - {cell: [26, 28], axis: h, direction: 1, patrol: [26, 28]}
  - {cell: [24, 18], axis: h, direction: -1, patrol: [16, 20]}
  - {cell: [24, 7], axis: h, direction: 1, patrol: [3, 9]}
regions: []
start_heading: 0
max_steps: 400          # 4x the route (4*H*W would be long)
collision_ends_episode: true
mover_phase: random
