# crowd_city256: held-out crowd case: a 256x256 city of blocks and streets 2-5 wide, 15 movers, long crossings.
# Description: made by `python -m hybridq.crowds` (hybridq/crowds.py, case 'city256'); a route of 450
#   steps (4-connected A*) with formations on it (8 long, 2 pack, 2 head_on: hybridq/world/formations.py),
#   16 shuttles. No default was tuned on it (README, Crowds).
# Movers: mover_phase random (a random cell of the patrol and direction at every reset).
# Termination: collision or goal -> terminated; max_steps -> truncated.
# Agents: hybrid.
name: crowd_city256
map: crowds/city256
scen: null
start: [17, 30]
goal: [242, 255]
movers:
  - {cell: [27, 63], axis: v, direction: 1, patrol: [19, 27]}
  - {cell: [25, 93], axis: v, direction: 1, patrol: [19, 27]}
  - {cell: [27, 127], axis: v, direction: -1, patrol: [25, 27]}
  - {cell: [25, 128], axis: v, direction: -1, patrol: [25, 27]}
  - {cell: [25, 129], axis: v, direction: 1, patrol: [25, 27]}
  - {cell: [31, 160], axis: v, direction: -1, patrol: [25, 31]}
  - {cell: [25, 199], axis: h, direction: -1, patrol: [195, 199]}
  - {cell: [30, 229], axis: v, direction: -1, patrol: [25, 31]}
  - {cell: [37, 252], axis: h, direction: 1, patrol: [249, 255]}
  - {cell: [71, 254], axis: h, direction: 1, patrol: [251, 255]}
  - {cell: [72, 254], axis: h, direction: -1, patrol: [251, 255]}
  - {cell: [73, 255], axis: h, direction: -1, patrol: [251, 255]}
  - {cell: [102, 250], axis: h, direction: 1, patrol: [249, 255]}
  - {cell: [138, 255], axis: v, direction: 1, patrol: [136, 138]}
  - {cell: [168, 249], axis: h, direction: -1, patrol: [249, 255]}
  - {cell: [204, 252], axis: h, direction: -1, patrol: [249, 255]}
regions: []
start_heading: 0
max_steps: 1800          # 4x the route (4*H*W would be long)
collision_ends_episode: true
mover_phase: random
