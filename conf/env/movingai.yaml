# movingai: any Moving AI benchmark map with start/goal pairs from its .scen file (spec §2).
# Description: `map` is a Moving AI .map file (`type octile` header; `.` `G` `S` passable,
#   `@` `O` `T` `W` blocked); each line of `scen_lines` (0-based, over the .scen's scenario
#   lines) becomes one scenario, all trained together. Without a .scen file, give start and goal.
#   Examples ship in hybridq/maps/movingai (empty-8-8, maze-32-32-2, room-32-32-4, arena).
# Movers: none by default (any listed here apply to every scenario).
# Termination: collision or goal -> terminated; max_steps (null: 4*H*W) -> truncated.
# Run (map is required, `???`):
#   python -m hybridq.train env=movingai env.map=/path/room-32-32-4.map \
#     env.scen=/path/room-32-32-4-even-1.scen env.scen_lines=[0,1,2]
#   python -m hybridq.train env=movingai env.map=/path/empty-8-8.map \
#     env.start=[0,0] env.goal=[7,7]
name: movingai
map: ???                 # required: path to the .map file
scen: null               # the .scen file (start/goal pairs, x = column, y = row)
scen_lines: [0]          # which .scen lines (0-based); one scenario per line
start: null              # [row, col]: an extra (or, without scen, the only) start...
goal: null               # ...and its goal
movers: []
regions: []
start_heading: 0         # 0 east, 1 north, 2 west, 3 south
max_steps: null          # null -> 4*H*W
collision_ends_episode: true
mover_phase: random      # random | fixed
