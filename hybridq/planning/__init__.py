"""Planning: A* paths, optimal-step baselines and direction fields (SPEC 7, 8).

Everything here works on numpy arrays in scenario coordinates; `stack_fields` hands the world
`[num_scenarios, H, W]` torch tensors.
"""

from hybridq.planning.astar import GoalUnreachable, astar, path_cost
from hybridq.planning.baselines import bfs_distances, optimal_steps, optimal_steps_batch
from hybridq.planning.direction_field import (
    DirectionField,
    direction_field,
    field_from_path,
    stack_fields,
)

__all__ = [
    "DirectionField",
    "GoalUnreachable",
    "astar",
    "bfs_distances",
    "direction_field",
    "field_from_path",
    "optimal_steps",
    "optimal_steps_batch",
    "path_cost",
    "stack_fields",
]
