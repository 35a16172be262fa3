"""The world's baked tables: one public record that both backends read, and its baking.

`WorldTables` (in the spirit of gymnax's `EnvParams`) holds every per-cell, per-action and
per-env table of a `World` as int64 numpy arrays, built once: the torch step reads them through
`torch.from_numpy` views (the same memory), the compiled kernels (`world/fused_step.py`) take
the record itself. Keys: `key = (frame_offset + cell) * 4 + heading` indexes the
per-(frame cell, heading) tables; `status = cell kind + 3 * mover hit + 6 * time up` indexes
`status_lut`; sensing is a 9-bit hit mask (bit `3 * k + d - 1`: sensor k at distance d),
`mask_code[mask]` its sensor code `forward * 16 + left * 4 + right`.

Movers are baked per slot `[B, M]` from what their kind declares (`maps/movers.py`): kind,
period, fixed-phase start, and where the slot's cells lie in one flat `mover_cell_list` of frame
cells; `world/movers.py` is the one home of their rules. `MoverLuts` holds the torch step's
collision and sensing lookups over the movers' located cells.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch

from hybridq.maps.movers import RANDOM_WALK
from hybridq.maps.scenario import Scenario
from hybridq.world.frame import SENSOR_RANGE, frame_cell, ray_offsets, step_offsets
from hybridq.world.outcomes import COLLISION, RUNNING, SUCCESS, TIMEOUT

# Rows of `WorldTables.status_lut`.
COLLIDED, TERMINATED, TRUNCATED, DONE, OUTCOME = range(5)
# Frames up to this many cells use unclamped mover offsets (mover tables: 108 entries per cell);
# larger frames clamp the offsets to the sensor window (two more ops per tick).
_REGION_MAX_FRAME = 1 << 15


class WorldTables(NamedTuple):
    """Per-cell, per-action and per-env tables of a `World` (int64 numpy arrays, built once)."""

    kind: np.ndarray  # [S * F]: 0 free, 1 blocked (walls, obstacles, frame border), 2 goal
    new_heading: np.ndarray  # [4 * A]: per (heading, action)
    move_offset: np.ndarray  # [4 * A]: frame offset of the move (0: none)
    ahead_offset: np.ndarray  # [4]: frame offset of the cell ahead, per heading
    status_lut: np.ndarray  # [5, 12]: collided, terminated, truncated, done, outcome per status
    static_mask: np.ndarray  # [S * F * 4]: 9-bit ray hits of the static map per key
    mask_code: np.ndarray  # [512]: hit mask -> sensor code
    ray_bits: np.ndarray  # [4, 2 * reach + 1]: hit bits of a cell at offset d - reach
    lanes: np.ndarray  # [S * F]: 1 on mover lane (patrol) cells
    frame_offset: np.ndarray  # [B]: base of each env's scenario in the frame tables
    scenario: np.ndarray  # [B]: each env's scenario index
    max_steps: np.ndarray  # [B]
    start_cell: np.ndarray  # [B]
    start_heading: np.ndarray  # [B]
    mover_kind: np.ndarray  # [B, M]: the slot's kind id (maps/movers.py)
    mover_first: np.ndarray  # [B, M]: where its cells start in mover_cell_list
    mover_len: np.ndarray  # [B, M]: how many cells it has (1 for a padding slot)
    mover_period: np.ndarray  # [B, M]: it moves every period-th tick
    mover_pause: np.ndarray  # [B, M]: its pause probability as a threshold of 2**24 (0: none)
    mover_start_at: np.ndarray  # [B, M]: fixed-phase start (index into its cells)
    mover_start_dir: np.ndarray  # [B, M]
    mover_cell_list: np.ndarray  # [sum of lengths]: the slots' frame cells (-1: padding)
    mover_nbr: np.ndarray  # [4 * sum of lengths]: a random walker's neighbour indices (-1 none)
    cell_row: np.ndarray  # [F]: row of each frame cell (kernels look it up: no division)
    cell_col: np.ndarray  # [F]: its column
    mover_near: np.ndarray  # [S * F]: bit m set if mover m can be sensed or met from the cell
    frame_width: int
    predict_ahead: bool  # observations carry mover_ahead (World.predict_ahead)


def contiguous_tables(w: WorldTables) -> WorldTables:
    """`w` with every array C-contiguous int64, the one layout the kernels are compiled for."""
    return WorldTables(
        *(np.ascontiguousarray(v, dtype=np.int64) if isinstance(v, np.ndarray) else v for v in w)
    )


def status_table(collision_ends_episode: bool) -> np.ndarray:
    """int64 `[5, 12]`: per status (cell kind + 3 * mover hit + 6 * time up) the tick's
    collided, terminated, truncated and done flags and its outcome code (rows `COLLIDED`...)."""
    flags = []
    for status in range(12):
        cell_kind, mover_hit, time_up = status % 3, (status // 3) % 2, status // 6
        collided = cell_kind == 1 or bool(mover_hit)
        success = cell_kind == 2 and not mover_hit
        terminated = success or (collided and collision_ends_episode)
        truncated = not terminated and bool(time_up)
        if success:
            outcome = SUCCESS
        elif collided and terminated:
            outcome = COLLISION
        else:
            outcome = TIMEOUT if truncated else RUNNING
        flags.append((collided, terminated, truncated, terminated or truncated, outcome))
    return np.ascontiguousarray(np.array(flags, dtype=np.int64).T)


def mask_codes() -> np.ndarray:
    """int64 `[512]`: the sensor code of each 9-bit hit mask (each sensor's nearest hit at
    distance d reads 4 - d)."""
    codes = np.zeros(512, dtype=np.int64)
    for mask in range(512):
        for k in range(3):
            bits = (mask >> (3 * k)) & 7
            if bits:  # the nearest hit is the lowest set bit
                codes[mask] += (4 - (bits & -bits).bit_length()) * (16, 4, 1)[k]
    return codes


def static_masks(blocked: np.ndarray, rays: np.ndarray, frame_size: int) -> np.ndarray:
    """int64 `[S * F * 4]`: per key the 9-bit mask of the blocked ray cells; rays from the
    frame border (which no robot stands on) are clamped to their scenario's frame."""
    F = frame_size
    cells = np.arange(blocked.shape[0])
    ray = (cells % F)[:, None, None] + rays[None]  # [S * F, 4, 9]
    hit = blocked[(cells - cells % F)[:, None, None] + np.clip(ray, 0, F - 1)]
    return (hit.astype(np.int64) << np.arange(9)).sum(2).reshape(-1)


def ray_bits(rays: np.ndarray) -> np.ndarray:
    """Per heading, the 9-bit hit mask of a cell at each frame offset from the robot (bit k:
    ray cell k of `rays`), so sensing a mover is one lookup instead of nine compares."""
    reach = int(np.abs(rays).max())
    bits = np.zeros((4, 2 * reach + 1), dtype=np.int64)
    for h in range(4):
        for k in range(9):
            bits[h, rays[h, k] + reach] |= 1 << k
    return bits


class MoverSlots(NamedTuple):
    """Per scenario and mover slot `[S, M]` (padded: a slot of one cell, -1), what its kind
    declares: kind id, period, pause threshold, fixed-phase start state, and its cells, at
    `first` .. `first + length - 1` of the flat `cell_list` (frame cells, in route order), and
    for a random walker each cell's neighbour indices at `4 * (first + at)` of `nbr`."""

    kind: np.ndarray
    first: np.ndarray
    length: np.ndarray
    period: np.ndarray
    pause: np.ndarray
    start_at: np.ndarray
    start_dir: np.ndarray
    cell_list: np.ndarray
    nbr: np.ndarray

    @property
    def stochastic(self) -> bool:
        """Some slot draws (it pauses or walks): its motion is not a function of its state."""
        return bool((self.pause > 0).any() or (self.kind == RANDOM_WALK).any())


def mover_slots(scenarios: Sequence[Scenario], frame_width: int) -> MoverSlots:
    S, M = len(scenarios), max((len(s.movers) for s in scenarios), default=0)
    kind = np.zeros((S, M), dtype=np.int64)
    first = np.zeros((S, M), dtype=np.int64)  # padding slots share entry 0, cell -1
    length = np.ones((S, M), dtype=np.int64)
    period = np.ones((S, M), dtype=np.int64)
    pause = np.zeros((S, M), dtype=np.int64)
    start_at = np.zeros((S, M), dtype=np.int64)
    start_dir = np.ones((S, M), dtype=np.int64)
    cell_list, nbr = [-1], [-1] * 4
    for i, s in enumerate(scenarios):
        for m, mv in enumerate(s.movers):
            kind[i, m], period[i, m], pause[i, m] = mv.kind_id, mv.period, mv.pause_threshold
            first[i, m], length[i, m] = len(cell_list), len(mv.cells)
            cell_list += [frame_cell(r, c, frame_width) for r, c in mv.cells]
            if mv.walks:
                nbr += [j for row in mv.neighbours for j in row]
            else:
                nbr += [-1] * (4 * len(mv.cells))
            start_at[i, m], start_dir[i, m], _ = mv.start_state()
    cells = np.array(cell_list, dtype=np.int64)
    return MoverSlots(
        kind, first, length, period, pause, start_at, start_dir, cells, np.array(nbr, np.int64)
    )


def mover_near_masks(slots: MoverSlots, frame_size: int, frame_width: int) -> np.ndarray:
    """int64 `[S * F]`: per frame cell, bit m set where mover m has a cell at a
    sensor ray's offset from it (any heading) or within two steps (a row plus a column step:
    what the cell ahead's prediction and the shield look at). The kernels' per-mover passes
    but the movers' own step skip the other movers (a mover elsewhere changes none of
    their answers). Every bit is set in a world of more than 63 movers."""
    S, M = slots.first.shape
    F, Wf = frame_size, frame_width
    if M > 63:
        return np.full(S * F, -1, dtype=np.int64)
    steps = step_offsets(Wf)  # one step per heading, and none
    two_steps = (steps[:, None] + steps[None, :]).reshape(-1)
    offsets = np.unique(np.concatenate([ray_offsets(Wf).reshape(-1), two_steps]))
    near = np.zeros(S * F, dtype=np.int64)
    for i in range(S):
        for m in range(M):
            first, n = slots.first[i, m], slots.length[i, m]
            cells = slots.cell_list[first : first + n]
            cells = cells[cells >= 0]  # a padding slot is skipped anyway
            seen = np.unique((cells[:, None] - offsets[None]).reshape(-1))
            seen = seen[(seen >= 0) & (seen < F)]
            near[i * F + seen] |= 1 << m
    return near


@dataclass(frozen=True)
class MoverLuts:
    """The torch step's mover lookups over *located cells* `cellx = region * R + C + cell`
    (`world/movers.py` `advance_movers` writes them), with region 0 for padding slots and 1 +
    (direction of the mover's last step: 0 E, 1 N, 2 W, 3 S, 4 none) otherwise.

    For a robot cell c, v = cellx - c lands in block `region` of width R at C + (mover cell -
    c), so one gather of a table over [context, region, offset] answers a per-mover question:
    with context = the robot's move, "does it collide with this mover (the mover takes the
    candidate cell, or they swap)?" (`hit_lut`); with context = the new heading (and c the new
    cell), "which ray cells does it block?" (`sense_lut`). Small frames use R = 2F (every offset
    fits, no clamping); large ones clamp offsets to `clamp` and keep region * R + C apart.
    """

    clamp: int | None
    block: int  # R
    centre: int  # C
    hit_lut: torch.Tensor  # bool [5 * 6 * R]
    hit_context: torch.Tensor  # int64 [4 * A]: per (heading, action) its block in hit_lut
    sense_lut: torch.Tensor  # int32 [4 * 6 * R]
    sense_context: torch.Tensor  # int64 [4]: per heading its block in sense_lut


def mover_luts(
    frame_size: int, frame_width: int, rays: np.ndarray, move_offset: np.ndarray
) -> MoverLuts:
    """Bake `MoverLuts` for a frame and its rays and moves."""
    F, Wf = frame_size, frame_width
    clamp = None if F <= _REGION_MAX_FRAME else 3 * Wf + SENSOR_RANGE + 1
    R, C = (2 * F, F) if clamp is None else (2 * clamp + 1, clamp)
    moves = step_offsets(Wf).tolist()
    hit = torch.zeros(5, 6, R, dtype=torch.bool)
    for o, off in enumerate(moves):
        for r in range(1, 6):
            hit[o, r, C + off] = True  # the mover's new cell is the candidate cell
            if off and moves[r - 1] == -off:
                hit[o, r, C] = True  # it steps onto the robot's cell from the candidate
    move_t = torch.as_tensor(move_offset)
    move_of = torch.where(move_t == 0, 4, 0)
    for o, off in enumerate(moves[:4]):
        move_of = torch.where(move_t == off, o, move_of)
    sense = torch.zeros(4, 6, R, dtype=torch.int32)
    for h in range(4):
        for b in range(9):
            sense[h, 1:, C + int(rays[h, b])] = 1 << b
    return MoverLuts(
        clamp=clamp,
        block=R,
        centre=C,
        hit_lut=hit.view(-1),
        hit_context=move_of * (6 * R),
        sense_lut=sense.view(-1),
        sense_context=torch.arange(4) * (6 * R),
    )


__all__ = [
    "COLLIDED",
    "DONE",
    "OUTCOME",
    "TERMINATED",
    "TRUNCATED",
    "MoverLuts",
    "MoverSlots",
    "WorldTables",
    "contiguous_tables",
    "mask_codes",
    "mover_luts",
    "mover_near_masks",
    "mover_slots",
    "ray_bits",
    "static_masks",
    "status_table",
]
