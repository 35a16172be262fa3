"""The world's baked tables: one public record that both backends read, and its baking.

`WorldTables` (in the spirit of gymnax's `EnvParams`) holds every per-cell, per-action and
per-env table of a `World` as int64 numpy arrays, built once: the torch step reads them through
`torch.from_numpy` views (the same memory), the compiled kernels (`world/fused_step.py`) take
the record itself. Keys: `key = (frame_offset + cell) * 4 + heading` indexes the
per-(frame cell, heading) tables; `status = cell kind + 3 * mover hit + 6 * time up` indexes
`status_lut`; sensing is a 9-bit hit mask (bit `3 * k + d - 1`: sensor k at distance d),
`mask_code[mask]` its sensor code `forward * 16 + left * 4 + right`.

`MoverCodes` holds the torch step's own mover tables (a mover tick as one gather): only the
torch backend reads them, the kernels apply the mover rule in a loop.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch

from hybridq.maps.scenario import Scenario, advance_mover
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
    mover_base: np.ndarray  # [B, M]: frame cell at along = 0 (-1: padding mover)
    mover_stride: np.ndarray  # [B, M]
    mover_lo: np.ndarray  # [B, M]
    mover_hi: np.ndarray  # [B, M]
    mover_start: np.ndarray  # [B, M]: fixed-phase start
    mover_start_dir: np.ndarray  # [B, M]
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


class MoverRows(NamedTuple):
    """Per scenario and mover `[S, M]` (padded: base -1, never moves): the patrol's frame cell
    at along = 0, its stride, range and fixed-phase start."""

    base: np.ndarray
    stride: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    start: np.ndarray
    direction: np.ndarray


def mover_rows(scenarios: Sequence[Scenario], frame_width: int) -> MoverRows:
    S, M = len(scenarios), max((len(s.movers) for s in scenarios), default=0)
    base = np.full((S, M), -1, dtype=np.int64)
    stride = np.zeros((S, M), dtype=np.int64)
    lo = np.zeros((S, M), dtype=np.int64)
    hi = np.zeros((S, M), dtype=np.int64)
    start = np.zeros((S, M), dtype=np.int64)
    direction = np.ones((S, M), dtype=np.int64)
    for i, s in enumerate(scenarios):
        for m, mv in enumerate(s.movers):
            base[i, m] = frame_cell(*mv.cell(0), frame_width)
            stride[i, m] = 1 if mv.axis == "h" else frame_width
            lo[i, m], hi[i, m] = mv.lo, mv.hi
            start[i, m], direction[i, m] = mv.start, mv.direction
    return MoverRows(base, stride, lo, hi, start, direction)


def mover_near_masks(rows: MoverRows, frame_size: int, frame_width: int) -> np.ndarray:
    """int64 `[S * F]`: per frame cell, bit m set where mover m's patrol has a cell at a
    sensor ray's offset from it (any heading) or within two steps (a row plus a column step:
    what the cell ahead's prediction and the shield look at). The kernels' per-mover passes
    but the movers' own step skip the other movers (a mover elsewhere changes none of
    their answers). Every bit is set in a world of more than 63 movers."""
    S, M = rows.base.shape
    F, Wf = frame_size, frame_width
    if M > 63:
        return np.full(S * F, -1, dtype=np.int64)
    steps = step_offsets(Wf)  # one step per heading, and none
    two_steps = (steps[:, None] + steps[None, :]).reshape(-1)
    offsets = np.unique(np.concatenate([ray_offsets(Wf).reshape(-1), two_steps]))
    near = np.zeros(S * F, dtype=np.int64)
    for i in range(S):
        for m in range(M):
            if rows.base[i, m] < 0:  # a padding mover is skipped anyway
                continue
            along = np.arange(rows.lo[i, m], rows.hi[i, m] + 1)
            cells = rows.base[i, m] + along * rows.stride[i, m]
            seen = np.unique((cells[:, None] - offsets[None]).reshape(-1))
            seen = seen[(seen >= 0) & (seen < F)]
            near[i * F + seen] |= 1 << m
    return near


@dataclass(frozen=True)
class MoverCodes:
    """The torch step's mover tables. A mover's code is its patrol slot + 4 * (along - lo) +
    dir + 1; per code: the next code (the mover rule, baked from `advance_mover`), along,
    direction and the *located cell* `cellx = region * R + C + cell`, with region 0 for padding
    movers and 1 + (direction of its last step: 0 E, 1 N, 2 W, 3 S, 4 none) otherwise.

    For a robot cell c, v = cellx - c lands in block `region` of width R at C + (mover cell -
    c), so one gather of a table over [context, region, offset] answers a per-mover question:
    with context = the robot's move, "does it collide with this mover (the mover takes the
    candidate cell, or they swap)?" (`hit_lut`); with context = the new heading (and c the new
    cell), "which ray cells does it block?" (`sense_lut`). Small frames use R = 2F (every offset
    fits, no clamping); large ones clamp offsets to `clamp` and keep region * R + C in
    `region`. Code tensors are int32: the per-mover tensors of a tick ([M * B]) are the largest.
    """

    clamp: int | None
    cellx: torch.Tensor  # int32 [codes]
    region: torch.Tensor | None  # int32 [codes] (clamped frames only)
    next: torch.Tensor  # int32 [codes]
    along: torch.Tensor  # int64 [codes]
    direction: torch.Tensor  # int64 [codes]
    env_major: torch.Tensor  # int32 [B * M]: mover-major index of env-major position b * M + m
    code_base: torch.Tensor  # int64 [B, M]: code = code_base + 4 * along + dir
    fixed_code: torch.Tensor  # int64 [B, M]: the fixed-phase start codes
    slot: torch.Tensor  # int64 [B, M]: first code of each env's mover slots
    span: torch.Tensor  # float32 [B, M]: patrol lengths
    span_max: torch.Tensor  # int64 [B, M]: span - 1
    hit_lut: torch.Tensor  # bool [5 * 6 * R]
    hit_context: torch.Tensor  # int64 [4 * A]: per (heading, action) its block in hit_lut
    sense_lut: torch.Tensor  # int32 [4 * 6 * R]
    sense_context: torch.Tensor  # int64 [4]: per heading its block in sense_lut


def mover_codes(
    rows: MoverRows, scenario_of_env: np.ndarray, frame_size: int, frame_width: int,
    rays: np.ndarray, move_offset: np.ndarray,
) -> MoverCodes:  # fmt: skip
    """Bake `MoverCodes` for movers `rows` `[S, M]` (M > 0) and the envs' scenarios."""
    S, M = rows.base.shape
    F, Wf = frame_size, frame_width
    clamp = None if F <= _REGION_MAX_FRAME else 3 * Wf + SENSOR_RANGE + 1
    R, C = (2 * F, F) if clamp is None else (2 * clamp + 1, clamp)
    sizes = 4 * (rows.hi - rows.lo + 1)
    first = np.concatenate([[0], np.cumsum(sizes.reshape(-1))[:-1]]).reshape(S, M)
    n_codes = int(sizes.sum())
    nxt = np.zeros(n_codes, dtype=np.int64)
    cell = np.zeros(n_codes, dtype=np.int64)
    region = np.zeros(n_codes, dtype=np.int64)
    along = np.zeros(n_codes, dtype=np.int64)
    dirs = np.ones(n_codes, dtype=np.int64)
    step_of = {1: 0, -Wf: 1, -1: 2, Wf: 3, 0: 4}  # frame offset of a step -> direction
    for i in range(S):
        for m in range(M):
            a_lo, a_hi = int(rows.lo[i, m]), int(rows.hi[i, m])
            for a in range(a_lo, a_hi + 1):
                for d in (-1, 1):
                    k = first[i, m] + 4 * (a - a_lo) + d + 1
                    a2, d2 = advance_mover(a, d, a_lo, a_hi)  # a padding mover stays
                    nxt[k] = first[i, m] + 4 * (a2 - a_lo) + d2 + 1
                    along[k], dirs[k] = a, d
                    if rows.base[i, m] >= 0:  # a code reached by a step in direction d
                        cell[k] = rows.base[i, m] + a * rows.stride[i, m]
                        region[k] = 1 + step_of[d * int(rows.stride[i, m])]
    i32 = torch.int32
    B = len(scenario_of_env)
    env_major = (torch.arange(B).unsqueeze(1) + torch.arange(M) * B).reshape(-1).to(i32)
    slot = torch.as_tensor(first[scenario_of_env])
    lo = torch.as_tensor(rows.lo[scenario_of_env])
    code_base = slot - 4 * lo + 1
    fixed_code = (
        code_base
        + 4 * torch.as_tensor(rows.start[scenario_of_env])
        + torch.as_tensor(rows.direction[scenario_of_env])
    )
    span = torch.as_tensor(rows.hi[scenario_of_env]) - lo + 1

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
    return MoverCodes(
        clamp=clamp,
        cellx=torch.as_tensor(region * R + C + cell if clamp is None else cell).to(i32),
        region=None if clamp is None else torch.as_tensor(region * R + C).to(i32),
        next=torch.as_tensor(nxt).to(i32),
        along=torch.as_tensor(along),
        direction=torch.as_tensor(dirs),
        env_major=env_major,
        code_base=code_base,
        fixed_code=fixed_code,
        slot=slot,
        span=span.to(torch.float32),
        span_max=span - 1,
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
    "MoverCodes",
    "MoverRows",
    "WorldTables",
    "contiguous_tables",
    "mask_codes",
    "mover_codes",
    "mover_near_masks",
    "mover_rows",
    "ray_bits",
    "static_masks",
    "status_table",
]
