"""Mixed-radix state encoding (SPEC 5).

A state is a tuple of named integer features; `StateEncoder` packs it into one integer that indexes
the dense Q-table. The encoding is row-major: the FIRST listed feature is the MOST significant
digit, exactly like `numpy.ravel_multi_index(values, radices)`, so for features `(f0, ..., fk)`

    index = f0 * (r1 * ... * rk) + f1 * (r2 * ... * rk) + ... + fk.

Two sensor features (`sensors`, `prev_sensors`) carry the three proximity readings (each 0..3,
SPEC 3) packed as `forward * 16 + left * 4 + right` (`pack_sensors`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import torch

from hybridq.learning.choices import FEATURES

SENSOR_FEATURES: tuple[str, ...] = ("sensors", "prev_sensors")

NUM_HEADINGS = 4
NUM_SENSORS = 3  # forward, forward-left, forward-right (SPEC 3)
SENSOR_LEVELS = 4  # a reading is 0..3
SENSOR_CODES = SENSOR_LEVELS**NUM_SENSORS  # 64
NUM_GOAL_DIRECTIONS = 8
# lane_ahead: the cell ahead is on no mover lane (0), on a lane crossing the heading (1), or on
# one along it (2)
LANE_RELATIONS = 3  # lane_here: the same for the robot's own cell
# mover_ahead: no mover on or next to the cell ahead (0), moving forward collides this tick (1),
# movers there but the cell ahead stays clear (2) (World.mover_ahead)
AHEAD_PREDICTIONS = 3
# guide_move (the hybrid's): the direction of the guidance's move relative to the robot, 0 ahead
# (also where it has none), 1 left, 2 behind, 3 right; it differs from path_heading where the
# blind-move rule routes the guidance around a lane
DEFAULT_PROGRESS_BINS = 4

_INT64_MAX = 2**63 - 1


def feature_radices(
    height: int, width: int, progress_bins: int = DEFAULT_PROGRESS_BINS
) -> dict[str, int]:
    """The radix (number of values) of every feature for an `height` x `width` map (SPEC 5)."""
    for name, v in (("height", height), ("width", width), ("progress_bins", progress_bins)):
        if int(v) != v or v < 1:
            raise ValueError(f"{name} must be a positive integer, got {v!r}")
    return {
        "position": int(height) * int(width),
        "heading": NUM_HEADINGS,
        "sensors": SENSOR_CODES,
        "prev_sensors": SENSOR_CODES,
        "goal_direction": NUM_GOAL_DIRECTIONS,
        "progress": int(progress_bins),
        "path_heading": NUM_HEADINGS,
        "lane_ahead": LANE_RELATIONS,
        "lane_here": LANE_RELATIONS,
        "mover_ahead": AHEAD_PREDICTIONS,
        "guide_move": NUM_HEADINGS,
    }


def pack_sensors(readings: torch.Tensor) -> torch.Tensor:
    """`[..., 3]` readings (forward, left, right; each 0..3) -> `[...]` int64 codes 0..63."""
    if readings.shape[-1:] != (NUM_SENSORS,):
        raise ValueError(
            f"readings must have a last dimension of 3, got shape {tuple(readings.shape)}"
        )
    r = readings.long()
    return r[..., 0] * (SENSOR_LEVELS * SENSOR_LEVELS) + r[..., 1] * SENSOR_LEVELS + r[..., 2]


def unpack_sensors(code: int | torch.Tensor) -> tuple[int, int, int] | torch.Tensor:
    """Inverse of `pack_sensors`: an int gives `(forward, left, right)`, a tensor `[..., 3]`."""
    if isinstance(code, torch.Tensor):
        c = code.long()
        return torch.stack(
            (
                c // (SENSOR_LEVELS * SENSOR_LEVELS),
                (c // SENSOR_LEVELS) % SENSOR_LEVELS,
                c % SENSOR_LEVELS,
            ),
            dim=-1,
        )
    c = int(code)
    if not 0 <= c < SENSOR_CODES:
        raise ValueError(f"sensor code must be in 0..{SENSOR_CODES - 1}, got {c}")
    return (
        c // (SENSOR_LEVELS * SENSOR_LEVELS),
        (c // SENSOR_LEVELS) % SENSOR_LEVELS,
        c % SENSOR_LEVELS,
    )


class StateEncoder:
    """Packs named integer features into one state index (first feature most significant).

    `features` is the ordered feature list, `radices` a mapping that holds (at least) the radix of
    each listed feature, e.g. `feature_radices(H, W, bins)`. Attributes: `features` and `radices`
    (tuples in feature order), `multipliers` (Python ints, `multipliers[-1] == 1`) and `num_states`
    (their exact Python-int product, however large).
    """

    def __init__(self, features: Sequence[str], radices: Mapping[str, int]) -> None:
        if isinstance(features, str):  # a bare string would silently iterate over characters
            raise TypeError(f"features must be a sequence of names, got the string {features!r}")
        feats = tuple(features)
        if not feats:
            raise ValueError(f"at least one feature is needed; allowed: {', '.join(FEATURES)}")
        seen: set[str] = set()
        for f in feats:
            if f not in FEATURES:
                raise ValueError(f"unknown state feature {f!r}; allowed: {', '.join(FEATURES)}")
            if f in seen:
                raise ValueError(
                    f"duplicate state feature {f!r} in {list(feats)}; "
                    f"allowed: {', '.join(FEATURES)}"
                )
            seen.add(f)
        rads: list[int] = []
        for f in feats:
            if f not in radices:
                raise ValueError(f"no radix given for state feature {f!r}")
            r = radices[f]
            if isinstance(r, bool) or int(r) != r or r < 1:
                raise ValueError(f"radix of {f!r} must be a positive integer, got {r!r}")
            rads.append(int(r))
        self.features: tuple[str, ...] = feats
        self.radices: tuple[int, ...] = tuple(rads)
        mults = [1] * len(rads)
        for i in range(len(rads) - 2, -1, -1):
            mults[i] = mults[i + 1] * rads[i + 1]
        self.multipliers: tuple[int, ...] = tuple(mults)
        self.num_states: int = math.prod(rads)  # exact Python int, no overflow

    # -- encoding ----------------------------------------------------------------------------
    def encode(self, values: Mapping[str, torch.Tensor], *, validate: bool = False) -> torch.Tensor:
        """Feature tensors (integer, broadcastable, usually `[B]`) -> int64 state indices.

        One fused multiply-add per feature. Extra keys in `values` are ignored. Values are trusted
        to be in range (checking costs a reduction per feature); pass `validate=True` to check.
        """
        if self.num_states - 1 > _INT64_MAX:
            raise OverflowError(
                f"{self.num_states} states do not fit in int64; use fewer or smaller features"
            )
        idx: torch.Tensor | None = None
        for f, r, m in zip(self.features, self.radices, self.multipliers, strict=True):
            try:
                v = values[f]
            except KeyError:
                msg = f"missing state feature {f!r}; encoder needs {list(self.features)}"
                raise KeyError(msg) from None
            v = torch.as_tensor(v).long()  # no copy when already int64
            if validate and v.numel() and (int(v.min()) < 0 or int(v.max()) >= r):
                raise ValueError(
                    f"feature {f!r} out of range 0..{r - 1}: min {int(v.min())}, max {int(v.max())}"
                )
            # `torch.add(a, b, alpha=m)` is one kernel computing a + m*b; the first step allocates
            # the output so the caller's tensors are never written to.
            idx = v * m if idx is None else torch.add(idx, v, alpha=m)
        assert idx is not None
        return idx

    def decode(
        self, index: int | torch.Tensor, *, readings: bool = True
    ) -> dict[str, int | tuple[int, int, int] | torch.Tensor]:
        """State index (int or int tensor) -> `{feature: value}`.

        With `readings=True` (the default) the sensor features are given as their three readings:
        a `(forward, left, right)` tuple for an int index, an `[..., 3]` tensor for a tensor index.
        With `readings=False` every feature is its raw digit, so `encode(decode(i, readings=False))
        == i`.
        """
        out: dict[str, Any] = {}
        if isinstance(index, torch.Tensor):
            i = index.long()
            for f, r, m in zip(self.features, self.radices, self.multipliers, strict=True):
                d = torch.div(i, m, rounding_mode="floor") % r
                out[f] = unpack_sensors(d) if readings and f in SENSOR_FEATURES else d
            return out
        i = int(index)
        if not 0 <= i < self.num_states:
            raise ValueError(f"state index {i} out of range 0..{self.num_states - 1}")
        for f, r, m in zip(self.features, self.radices, self.multipliers, strict=True):
            d = (i // m) % r
            out[f] = unpack_sensors(d) if readings and f in SENSOR_FEATURES else d
        return out

    # -- description -------------------------------------------------------------------------
    def describe(self) -> dict[str, Any]:
        """JSON-able description: `{"features": [...], "radices": [...], "num_states": N}`."""
        return {
            "features": list(self.features),
            "radices": list(self.radices),
            "num_states": self.num_states,
        }

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, StateEncoder):
            return NotImplemented
        return self.features == other.features and self.radices == other.radices

    def __hash__(self) -> int:
        return hash((self.features, self.radices))

    def __repr__(self) -> str:
        body = ", ".join(f"{f}={r}" for f, r in zip(self.features, self.radices, strict=True))
        return f"StateEncoder({body}; num_states={self.num_states})"
