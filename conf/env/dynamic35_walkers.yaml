# dynamic35_walkers: dynamic35 with its six movers as random walkers (MiniGrid's
#   Dynamic-Obstacles rule), each in its patrol's box (the patrol, one cell wider on each side
#   across it; walls and machines excluded).
# Description: the static35 floor (start (33, 1), goal (1, 33); shortest route 64 steps), the
#   six boxes across the shortest routes where dynamic35's shuttles patrol: bays A and B, the
#   approach to G, the bottom aisle and the aisles between the lines. Map: hybridq/maps/dynamic35.map.
# Movers: 6 random walkers: each tick a uniformly random one of stay and the free 4-neighbours
#   inside the box. Their next cell is a draw, so the robot's one-tick prediction says "may
#   collide" (mover_ahead 3) where a walker could step in its way; nothing is certain.
# Action Space: the agent's (relative5 by default: forward, backward, turn_left, turn_right, wait).
# Rewards: the agent's scheme (shaped by default).
# Termination: collision or goal -> terminated; max_steps (null: 4*H*W = 4900) -> truncated.
#   Some episodes have no collision-free route at all (a walker can stand in a gap for long):
#   eval.json's feasible_rate counts the ones that had one (the hindsight search on the
#   episode's recorded walker trajectories), and success_feasible the successes among them.
name: dynamic35_walkers
map: dynamic35
scen: null
scen_lines: [0]
start: null
goal: null
movers:
  - {kind: random_walk, cell: [27, 7], area: [26, 6, 28, 9]}     # bay A's gap (line A)
  - {kind: random_walk, cell: [18, 18], area: [17, 16, 19, 19]}  # bay B's gap (line B)
  - {kind: random_walk, cell: [4, 29], area: [3, 25, 5, 33]}     # the approach to G
  - {kind: random_walk, cell: [31, 4], area: [29, 3, 33, 5]}     # the bottom aisle
  - {kind: random_walk, cell: [22, 13], area: [21, 12, 24, 14]}  # aisle A-B
  - {kind: random_walk, cell: [12, 22], area: [11, 21, 14, 23]}  # aisle B-C
regions: []
start_heading: 0
max_steps: null
collision_ends_episode: true
mover_phase: random
