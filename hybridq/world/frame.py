"""The padded frame: every scenario's grid in one flat index space.

All scenarios of a world sit in one frame of `PAD` wall cells around the largest grid, flattened
row-major (`frame_width` cells a row), so every per-cell table is a flat `[S * F]` array and a
move is a frame-index offset. This module holds the geometry and the tables that depend only on
it and on the action set.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from hybridq.maps.scenario import HEADING_DELTAS, Scenario
from hybridq.world.choices import ACTION_SETS

SENSOR_RANGE = 3
PAD = SENSOR_RANGE  # rays from any in-grid cell stay inside the frame
# Sensor codes `forward * 16 + left * 4 + right` of three readings 0..3 (SPEC 3).
SENSOR_CODES = 64

# Goal-direction sectors as the report numbers them, indexed by round(angle / 45deg) mod 8
# with angle measured counter-clockwise from east: east, NE, N, NW, W, SW, S, SE.
_SECTOR_OF_OCTANT = (3, 2, 1, 0, 7, 6, 5, 4)


def frame_cell(row: int, col: int, frame_width: int) -> int:
    """Frame index of scenario cell (row, col)."""
    return (row + PAD) * frame_width + (col + PAD)


def frame_table(
    arrays: Sequence[np.ndarray], frame_height: int, frame_width: int, fill: float | bool | int
) -> np.ndarray:
    """Stack per-scenario `[H_s, W_s]` arrays into one flat `[S * Hf * Wf]` frame table."""
    first = np.asarray(arrays[0])
    out = np.full((len(arrays), frame_height, frame_width), fill, dtype=first.dtype)
    for i, a in enumerate(arrays):
        a = np.asarray(a)
        out[i, PAD : PAD + a.shape[0], PAD : PAD + a.shape[1]] = a
    return out.reshape(-1)


def step_offsets(frame_width: int) -> np.ndarray:
    """int64 `[5]`: the frame offset of one step per heading (E, N, W, S), then 0 (no move)."""
    return np.array([dr * frame_width + dc for dr, dc in HEADING_DELTAS] + [0], dtype=np.int64)


def action_tables(actions: str, turn_moves: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Per (heading, action): the new heading and the heading of the move (-1: no move)."""
    if actions not in ACTION_SETS:
        raise ValueError(f"unknown action set {actions!r} (choose from {sorted(ACTION_SETS)})")
    n = len(ACTION_SETS[actions])
    new_heading = np.zeros((4, n), dtype=np.int64)
    move = np.full((4, n), -1, dtype=np.int64)
    for h in range(4):
        left, right, back = (h + 1) % 4, (h + 3) % 4, (h + 2) % 4
        if actions == "relative5":
            new_heading[h] = (h, h, left, right, h)
            move[h] = (h, back, left if turn_moves else -1, right if turn_moves else -1, -1)
        else:
            new_heading[h] = (1, 3, 2, 0, left, right)
            move[h] = (1, 3, 2, 0, -1, -1)
    return new_heading, move


def ray_offsets(frame_width: int) -> np.ndarray:
    """int64 `[4 headings, 9]`: the frame offsets of the sensor rays' cells, ray cell
    `3 * k + d - 1` for sensor k (forward, forward-left, forward-right) at distance d.

    Forward is the heading h; forward-left steps h and h + 1; forward-right h and h - 1."""
    rays = np.zeros((4, 9), dtype=np.int64)
    for h in range(4):
        fwd = np.array(HEADING_DELTAS[h])
        dirs = (fwd, fwd + HEADING_DELTAS[(h + 1) % 4], fwd + HEADING_DELTAS[(h + 3) % 4])
        for k, (dr, dc) in enumerate(dirs):
            for d in range(1, SENSOR_RANGE + 1):
                rays[h, 3 * k + d - 1] = d * (dr * frame_width + dc)
    return rays


def lane_mask(scenario: Scenario) -> np.ndarray:
    """int64 `[H, W]`: the cells the scenario's movers can occupy (their lanes), with the axes
    each mover's kind declares for them (`Mover.cell_axes`: bit 0 horizontal, bit 1
    vertical)."""
    mask = np.zeros(scenario.shape, dtype=np.int64)
    for mv in scenario.movers:
        for (r, c), axes in zip(mv.cells, mv.cell_axes, strict=True):
            mask[r, c] |= axes
    return mask


def goal_sector(d_row: np.ndarray, d_col: np.ndarray) -> np.ndarray:
    """Sector (report numbering) of the vector (d_row, d_col) from the robot to the goal."""
    angle = np.arctan2(-np.asarray(d_row, float), np.asarray(d_col, float))
    octant = np.round(angle / (np.pi / 4)).astype(np.int64) % 8
    return np.asarray(_SECTOR_OF_OCTANT)[octant]
