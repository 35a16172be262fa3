"""What the batched world hands out: its per-env state, observations and a tick's result.

The fused step (`world/fused_step.py`) writes its results into numpy arrays and hands them out
*deferred*: each field becomes a tensor (`torch.from_numpy`, the same memory) the first time
it is read. At B=1 making a tensor and freeing it cost ~3 us each, and a step has ~20 of them,
most of which a caller never reads; `field_array` reads a field as numpy without one. The
fields are cut from the step's few buffers only when asked for (`BufferFields`).
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

import numpy as np
import torch


class _Deferred:
    """Fields held as numpy arrays in `_arrays` until first read, then as tensors."""

    def __getattr__(self, name: str) -> Any:  # only called for a name not set on the object
        arrays = self.__dict__.get("_arrays")
        if arrays is not None and name in arrays:
            value = self.__dict__[name] = torch.from_numpy(arrays.pop(name))
            return value
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")


def deferred(
    cls: type, values: dict[str, Any], arrays: dict[str, np.ndarray] | BufferFields
) -> Any:
    """An instance of the dataclass `cls` with `values` set and `arrays` (numpy, or the
    `BufferFields` that cut them) wrapped as tensors when first read. Together they give every
    field."""
    obj = object.__new__(cls)
    d = obj.__dict__
    d.update(values)
    d["_arrays"] = arrays
    return obj


class BufferFields:
    """A deferred record's numpy fields as slices of a few buffers, cut when first asked for
    (`deferred` takes it in place of a dict of arrays): at B=1 a step hands out ~20 fields,
    most never read, and cutting each costs ~0.3 us. `layout` maps a field to its
    `(buffer number, start, stop, shape or None)`; it is shared by every step of a world."""

    __slots__ = ("buffers", "layout", "taken")

    def __init__(self, buffers: tuple[np.ndarray, ...], layout: dict[str, tuple]) -> None:
        self.buffers, self.layout = buffers, layout
        self.taken: set[str] | None = None  # fields popped (made tensors)

    def __contains__(self, name: object) -> bool:
        return name in self.layout and (self.taken is None or name not in self.taken)

    def __getitem__(self, name: str) -> np.ndarray:
        taken = self.taken
        if taken is not None and name in taken:
            raise KeyError(name)
        k, start, stop, shape = self.layout[name]  # (a KeyError for a name not laid out)
        view = self.buffers[k][start:stop]
        return view if shape is None else view.reshape(shape)

    def get(self, name: str, default: Any = None) -> Any:
        try:
            return self[name]
        except KeyError:
            return default

    def pop(self, name: str) -> np.ndarray:
        view = self[name]
        if self.taken is None:
            self.taken = set()
        self.taken.add(name)
        return view


def field_array(obj: Any, name: str) -> np.ndarray | None:
    """A field as numpy (the same memory), without making a tensor of a deferred one."""
    d = obj.__dict__
    if name in d:
        value = d[name]
        return None if value is None else value.numpy()
    return d["_arrays"][name]


@dataclass
class WorldState(_Deferred):
    """Per-env dynamic state; `World.step` updates it in place."""

    cell: torch.Tensor  # int64 [B] frame index of the robot
    heading: torch.Tensor  # int64 [B]
    sensors: torch.Tensor  # int64 [B, 3] current readings (forward, left, right)
    prev_sensors: torch.Tensor  # int64 [B, 3] readings of the previous tick
    steps: torch.Tensor  # int64 [B] ticks into the episode
    mover_along: torch.Tensor  # int64 [B, M] position along each mover's axis
    mover_dir: torch.Tensor  # int64 [B, M] +1 / -1

    def clone(self) -> WorldState:
        return WorldState(**{f.name: getattr(self, f.name).clone() for f in fields(self)})

    def defer(self, arrays: dict[str, np.ndarray] | BufferFields) -> None:
        """Replace every field by the given numpy arrays, wrapped when first read."""
        d = self.__dict__
        for name in STATE_FIELDS:
            d.pop(name, None)
        d["_arrays"] = arrays


STATE_FIELDS = tuple(f.name for f in fields(WorldState))


@dataclass
class Observation(_Deferred):
    """The robot's pose and readings; per-cell features come from `World.features`."""

    cell: torch.Tensor
    heading: torch.Tensor
    sensors: torch.Tensor
    prev_sensors: torch.Tensor
    # int64 [B] `mover_ahead` (World.predict_ahead): 0 no mover on or next to the cell ahead,
    # 1 moving forward collides with one this tick, 2 movers there but forward is clear.
    # None when the world does not predict (no encoder asks for it).
    mover_ahead: torch.Tensor | None = None


# A default is a class attribute, which would be found before `__getattr__` looks at the
# deferred arrays; the generated `__init__` keeps its own copy of the default.
del Observation.mover_ahead


@dataclass
class StepResult(_Deferred):
    obs: Observation  # after auto-reset: what the agent acts on next
    next_obs: Observation  # before auto-reset: the tick's true successor (for bootstrapping)
    terminated: torch.Tensor  # bool [B]
    truncated: torch.Tensor  # bool [B]
    outcome: torch.Tensor  # int64 [B]: RUNNING, SUCCESS, COLLISION, TIMEOUT
    collided: torch.Tensor  # bool [B] (also when collisions do not end the episode)
    episode_steps: torch.Tensor  # int64 [B] ticks of the episode including this one

    @property
    def done(self) -> torch.Tensor:
        """`terminated | truncated`: the envs the step reset. A fused step's kernel writes it
        (a tensor over that memory: ~3 us at B=1, against ~11 us for two fields and an or)."""
        arrays = self.__dict__.get("_arrays")
        done = arrays.get("done") if arrays is not None else None
        return self.terminated | self.truncated if done is None else torch.from_numpy(done)
