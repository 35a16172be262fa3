# generated: seeded training worlds of several styles, with movers across their routes
# (hybridq/world/generator.py), all trained together with one table.
# Description: `num_maps` worlds, style in turn from `styles` (rooms: walls with 1-2 cell doors;
#   aisles: rectangular machine blocks with aisles 1-3 wide; scatter: random obstacle cells;
#   open: empty floor; maze: corridors 2 cells wide, a few loops), rows and columns drawn
#   from `size`, a start and a goal at least half the map apart, `mover_count` shuttles across
#   the A* route (perpendicular to it, up to 3 cells each way; in a quarter of the worlds a
#   crossing also gets a second shuttle meeting it on the next route cell). `world_seed` fixes the
#   worlds: the run's `seed` does not change them.
#   `python -m hybridq.plan generated --world N` draws world N.
# Termination: collision or goal -> terminated; max_steps (null: 4*H*W of each world) ->
#   truncated.
# Agents: hybrid (its state is position-free, so the table can be used on other maps:
#   `python -m hybridq.evaluate RUN_DIR env=dynamic35`). Two million episodes over the 512
#   worlds (`agent.episodes=2000000 num_envs=2048 eval_every=0`, 2-3 minutes here) is what
#   `python -m hybridq.transfer` trains.
name: generated
map: generated
num_maps: 512
size: [8, 48]
styles: [rooms, aisles, scatter, open, maze]
mover_count: [1, 6]
world_seed: 0
start_heading: 0
max_steps: null          # null -> 4*H*W per world
collision_ends_episode: true
mover_phase: random      # random | fixed
