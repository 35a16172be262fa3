"""Direction fields: the A* path of a scenario baked into per-cell tables (SPEC 7).

The hybrid agent does no search during a tick: it reads the wanted heading of its cell from a
field built once per scenario. On the path the wanted heading points to the next path node; in
free space one of two rules applies (`nearest_node`, the report's; `rejoin`, ours). The field
also holds the progress feature of SPEC 3.

All arrays are numpy `[H, W]` in scenario coordinates; `stack_fields` pads and stacks them into
`[num_scenarios, H, W]` torch tensors for the world.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from hybridq.maps.scenario import HEADING_DELTAS, Cell, Scenario
from hybridq.planning.astar import astar
from hybridq.planning.baselines import bfs_distances
from hybridq.planning.choices import RULES

if TYPE_CHECKING:
    import torch


@dataclass(frozen=True, eq=False)
class DirectionField:
    """The A* path of one scenario as per-cell tables (numpy `[H, W]`, scenario coordinates).

    Headings are 0 east, 1 north, 2 west, 3 south; -1 means "no wanted heading" (obstacles, the
    goal, cells that cannot reach the path).
    """

    path: list[Cell]
    on_path: np.ndarray  # bool: the cell is a path node
    path_index: np.ndarray  # int32: index of the node on the path, -1 off path
    path_heading: np.ndarray  # int8: heading from node i to node i+1; -1 off path and at the goal
    nearest_index: np.ndarray  # int32: index of the Euclidean-nearest path node (ties: lowest)
    progress: np.ndarray  # float32: nearest_index / (len(path) - 1)
    nearest_node_heading: np.ndarray  # int8: the report's free-space rule
    rejoin_heading: np.ndarray  # int8: first step of a shortest route back to the path

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(self.on_path.shape)  # type: ignore[return-value]

    def heading(self, rule: str) -> np.ndarray:
        """The wanted heading per cell under a free-space rule: "nearest_node" or "rejoin"."""
        if rule == "nearest_node":
            return self.nearest_node_heading
        if rule == "rejoin":
            return self.rejoin_heading
        raise ValueError(f"unknown direction-field rule {rule!r} (expected one of {RULES})")


def _step_heading(a: Cell, b: Cell) -> int:
    delta = (b[0] - a[0], b[1] - a[1])
    try:
        return HEADING_DELTAS.index(delta)
    except ValueError:
        raise ValueError(f"path step {a} -> {b} is not a 4-connected move") from None


def direction_field(scenario: Scenario, connectivity: int = 4) -> DirectionField:
    """Build the direction field of `scenario` from its 4-connected A* path (movers ignored).

    Only `connectivity=4` is supported: the robot's headings are the four compass directions, so
    a diagonal path step has no heading. Raises `GoalUnreachable` if the goal cannot be reached.
    """
    if connectivity != 4:
        raise ValueError(
            f"direction fields need a 4-connected path (the robot has 4 headings), "
            f"not connectivity={connectivity}"
        )
    path = astar(scenario.blocked, scenario.start, scenario.goal, connectivity=4)
    return field_from_path(scenario.blocked, path)


def field_from_path(blocked: np.ndarray, path: list[Cell]) -> DirectionField:
    """The direction field of a given 4-connected path (a list of distinct free cells)."""
    blocked = np.asarray(blocked, dtype=bool)
    h, w = blocked.shape
    if not path:
        raise ValueError("cannot build a direction field from an empty path")
    path = [(int(r), int(c)) for r, c in path]
    rows = np.array([r for r, _ in path])
    cols = np.array([c for _, c in path])
    if blocked[rows, cols].any():
        raise ValueError("the path crosses an obstacle")
    n = len(path)

    on_path = np.zeros((h, w), dtype=bool)
    on_path[rows, cols] = True
    if int(on_path.sum()) != n:
        raise ValueError("the path visits a cell twice")
    path_index = np.full((h, w), -1, dtype=np.int32)
    path_index[rows, cols] = np.arange(n, dtype=np.int32)
    headings = np.array([_step_heading(a, b) for a, b in zip(path, path[1:], strict=False)])
    path_heading = np.full((h, w), -1, dtype=np.int8)
    path_heading[rows[:-1], cols[:-1]] = headings

    # Euclidean nearest path node, one node at a time so memory stays O(H*W). The strict `<` keeps
    # the first (lowest) index on ties; squared integer distances make ties exact.
    rr, cc = np.mgrid[0:h, 0:w]
    best = np.full((h, w), np.iinfo(np.int64).max, dtype=np.int64)
    nearest_index = np.zeros((h, w), dtype=np.int32)
    for i, (r, c) in enumerate(path):
        d2 = (rr - r) ** 2 + (cc - c) ** 2
        closer = d2 < best
        best[closer] = d2[closer]
        nearest_index[closer] = i
    progress = (nearest_index / max(n - 1, 1)).astype(np.float32)

    # The report's rule: the heading of the nearest path node. The goal has no outgoing step, so
    # cells nearest to it take the heading of the last step into it.
    node_heading = np.append(headings, headings[-1] if n > 1 else -1).astype(np.int8)
    nearest_node_heading = np.where(blocked, -1, node_heading[nearest_index]).astype(np.int8)
    nearest_node_heading[on_path] = path_heading[on_path]

    rejoin_heading = _rejoin_headings(blocked, path)
    rejoin_heading[on_path] = path_heading[on_path]

    return DirectionField(
        path=path,
        on_path=on_path,
        path_index=path_index,
        path_heading=path_heading,
        nearest_index=nearest_index,
        progress=progress,
        nearest_node_heading=nearest_node_heading,
        rejoin_heading=rejoin_heading,
    )


def _rejoin_headings(blocked: np.ndarray, path: list[Cell]) -> np.ndarray:
    """First step of a shortest 4-connected route from each free cell to the path (int8).

    Multi-source BFS from all path nodes. Tie-breaking, in order: the fewest steps to the path;
    then the path node furthest along the path (most progress: a cell between two stretches of
    the path rejoins the later one); then the lowest heading number (east, north, west, south).
    Following the headings keeps both the distance and the chosen node, so a route ends on the
    path node it was chosen for. -1 on obstacles and on cells that cannot reach the path.
    """
    h, w = blocked.shape
    pw = w + 2
    free = np.pad(~blocked, 1, constant_values=False).ravel().tolist()
    size = len(free)
    padded = np.pad(bfs_distances(blocked, path), 1, constant_values=-1).ravel()
    dist = padded.tolist()
    label = [-1] * size  # the path node a shortest route from this cell ends on
    for k, (r, c) in enumerate(path):
        label[(r + 1) * pw + c + 1] = k
    off_path = np.flatnonzero(padded > 0)
    order = off_path[np.argsort(padded[off_path], kind="stable")].tolist()
    offsets = [dr * pw + dc for dr, dc in HEADING_DELTAS]

    heading = [-1] * size
    # Cells by increasing distance: every neighbour one step nearer already has its final
    # label when the cell is decided.
    for i in order:
        nearer = dist[i] - 1
        best_label, best_heading = -1, -1
        for k, o in enumerate(offsets):
            j = i + o
            if dist[j] == nearer and free[j] and label[j] > best_label:
                best_label, best_heading = label[j], k
        label[i], heading[i] = best_label, best_heading
    out = np.asarray(heading, dtype=np.int8).reshape(h + 2, pw)[1:-1, 1:-1]
    return out.copy()


def stack_fields(
    fields: list[DirectionField],
    shape: tuple[int, int] | None = None,
    rule: str = "rejoin",
) -> dict[str, torch.Tensor]:
    """Stack fields into `[num_scenarios, H, W]` tensors for the world.

    `shape` defaults to the largest field's; a smaller scenario occupies the top-left corner and
    the rest is padded with heading -1, on_path False, progress 0. Returns `heading` (int8, under
    `rule`), `on_path` (bool), `progress` (float32), `path_heading` (int8).
    """
    import torch  # here, not at module level: `python -m hybridq.plan` never needs it

    if rule not in RULES:
        raise ValueError(f"unknown direction-field rule {rule!r} (expected one of {RULES})")
    if shape is None:
        if not fields:
            raise ValueError("stack_fields needs at least one field or an explicit shape")
        shape = (max(f.shape[0] for f in fields), max(f.shape[1] for f in fields))
    height, width = int(shape[0]), int(shape[1])
    s = len(fields)
    heading = np.full((s, height, width), -1, dtype=np.int8)
    on_path = np.zeros((s, height, width), dtype=bool)
    progress = np.zeros((s, height, width), dtype=np.float32)
    path_heading = np.full((s, height, width), -1, dtype=np.int8)
    for k, f in enumerate(fields):
        h, w = f.shape
        if h > height or w > width:
            raise ValueError(f"field {k} is {h}x{w}, larger than the stack shape {height}x{width}")
        heading[k, :h, :w] = f.heading(rule)
        on_path[k, :h, :w] = f.on_path
        progress[k, :h, :w] = f.progress
        path_heading[k, :h, :w] = f.path_heading
    return {
        "heading": torch.from_numpy(heading),
        "on_path": torch.from_numpy(on_path),
        "progress": torch.from_numpy(progress),
        "path_heading": torch.from_numpy(path_heading),
    }
