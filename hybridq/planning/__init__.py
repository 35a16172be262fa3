"""Planning: A* paths, optimal-step baselines and direction fields (SPEC 7, 8).

`astar.py` (A*, `GoalUnreachable`), `baselines.py` (BFS distances, optimal steps among movers),
`direction_field.py` (the per-cell guidance tables, `stack_fields`), `lane_safe.py` (the lane
safety tables) and `choices.py` (the configurable rule). Everything works on numpy arrays in
scenario coordinates; `stack_fields` hands the world `[num_scenarios, H, W]` torch tensors.
This file imports nothing, so the config schema reads `choices.py` without numpy.
"""
