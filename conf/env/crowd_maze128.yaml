# crowd_maze128: held-out crowd case: a 128x128 maze with corridors 3 wide, 18 movers of all three designs.
# Description: made by `python -m hybridq.crowds` (hybridq/crowds.py, case 'maze128'); a route of 352
#   steps (4-connected A*) with formations on it (4 pack, 4 long, 4 head_on: hybridq/world/formations.py),
#   19 shuttles. No default was tuned on it (README, Crowds).
# Movers: mover_phase random (a random cell of the patrol and direction at every reset).
# Termination: collision or goal -> terminated; max_steps -> truncated.
# Agents: hybrid.
name: crowd_maze128
map: crowds/maze128
scen: null
start: [123, 123]
goal: [1, 1]
movers:
  - {cell: [99, 122], axis: h, direction: -1, patrol: [121, 123]}
  - {cell: [98, 123], axis: h, direction: -1, patrol: [121, 123]}
  - {cell: [91, 113], axis: h, direction: -1, patrol: [109, 115]}
  - {cell: [73, 117], axis: v, direction: -1, patrol: [73, 76]}
  - {cell: [71, 102], axis: v, direction: 1, patrol: [69, 72]}
  - {cell: [70, 101], axis: v, direction: 1, patrol: [69, 72]}
  - {cell: [71, 100], axis: v, direction: -1, patrol: [69, 72]}
  - {cell: [68, 83], axis: v, direction: 1, patrol: [67, 75]}
  - {cell: [66, 63], axis: v, direction: 1, patrol: [66, 68]}
  - {cell: [52, 59], axis: h, direction: 1, patrol: [57, 59]}
  - {cell: [51, 58], axis: h, direction: 1, patrol: [57, 59]}
  - {cell: [50, 59], axis: h, direction: 1, patrol: [57, 59]}
  - {cell: [38, 45], axis: v, direction: -1, patrol: [37, 44]}
  - {cell: [24, 32], axis: v, direction: 1, patrol: [21, 24]}
  - {cell: [14, 21], axis: v, direction: 1, patrol: [13, 15]}
  - {cell: [14, 22], axis: v, direction: 1, patrol: [13, 15]}
  - {cell: [13, 23], axis: v, direction: 1, patrol: [13, 15]}
  - {cell: [6, 22], axis: h, direction: 1, patrol: [21, 27]}
  - {cell: [9, 5], axis: h, direction: 1, patrol: [5, 8]}
regions: []
start_heading: 0
max_steps: 1408          # 4x the route (4*H*W would be long)
collision_ends_episode: true
mover_phase: random
