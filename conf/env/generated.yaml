# generated: seeded training worlds of several styles, with movers across their routes
# (hybridq/world/generator.py), all trained together with one table.
# Description: `num_maps` worlds, style in turn from `styles` (rooms: walls with 1-2 cell doors;
#   aisles: rectangular machine blocks with aisles 1-3 wide; scatter: random obstacle cells;
#   open: empty floor; maze: corridors 2 cells wide, a few loops), rows and columns drawn
#   from `size`, a start and a goal at least half the map apart, `mover_count` movers across
#   the A* route (perpendicular to it, up to 3 cells each way; in a quarter of the worlds a
#   crossing also gets a second mover meeting it on the next route cell); a `mover_along`
#   share of them is turned to run along the route there (head-on, or following the robot);
#   each is of a kind drawn with the `mover_kinds` weights: shuttle; pausing (a shuttle
#   stopping with probability 0.1-0.4 a tick); random_walk (in its patrol's box, one cell
#   wider on each side where free); loop (round its patrol and the free lane beside it).
#   `world_seed` fixes the worlds: the run's `seed` does not change them.
# Mix measured with `python -m hybridq.transfer` (2M episodes; seeds 0 and 2, then 0-2; the
#   training then set to 3M, which took the hospital from 94.5-97.5 % to 95-98 %): the
#   shuttle-only worlds gave hospital 84 % and dynamic35_walkers 89 %; shuttle 0.4 with more
#   walkers: hospital 93-94.5 %, but empty8 96.5-99.5 % with collisions; shuttle 0.6 as here:
#   along 0 hospital 89-93.5 %, along 0.25 hospital 98-99 % but empty8 98.5-99 % with
#   collisions, along 0.4 empty8 93 % (seed 0), along 0.5 (the default) see the README.
#   `python -m hybridq.plan generated --world N` draws world N.
# Termination: collision or goal -> terminated; max_steps (null: 4*H*W of each world) ->
#   truncated.
# Agents: hybrid (its state is position-free, so the table can be used on other maps:
#   `python -m hybridq.evaluate RUN_DIR env=dynamic35`). Three million episodes over the 512
#   worlds (`agent.episodes=3000000 num_envs=2048 eval_every=0`, 1-2 minutes here) is what
#   `python -m hybridq.transfer` trains.
name: generated
map: generated
num_maps: 512
size: [8, 48]
styles: [rooms, aisles, scatter, open, maze]
mover_count: [1, 6]
mover_kinds: {shuttle: 0.6, pausing: 0.15, random_walk: 0.15, loop: 0.1}
mover_along: 0.5
# formations: a share of the worlds whose movers are packs, head-on stretches and long
# crossings instead (hybridq/world/formations.py). 0.5 (seed 0) took the crowd cases up
# (crowd_arena 62 -> 91.5 %, crowd_maze4 44 -> 59 %) and the shipped maps down
# (movingai_maze32 91 % with 9 % collisions, hospital 91 %); 0.2: movingai_room32 61.5 %.
formations: 0.0
world_seed: 0
start_heading: 0
max_steps: null          # null -> 4*H*W per world
collision_ends_episode: true
mover_phase: random      # random | fixed
