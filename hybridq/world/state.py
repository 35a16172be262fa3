"""What the batched world hands out: its per-env state, observations and a tick's result, as
dataclasses of tensors (as gymnax's `EnvState`)."""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch


@dataclass
class WorldState:
    """Per-env dynamic state; `World.step` replaces its fields, the fused training tick writes
    them in place."""

    cell: torch.Tensor  # int64 [B] frame index of the robot
    heading: torch.Tensor  # int64 [B]
    sensors: torch.Tensor  # int64 [B, 3] current readings (forward, left, right)
    prev_sensors: torch.Tensor  # int64 [B, 3] readings of the previous tick
    steps: torch.Tensor  # int64 [B] ticks into the episode
    # The movers' state (`world/movers.py`): per slot the index of its cell in its cell list
    # (a shuttle's: along - lo), its direction and its period's countdown.
    mover_at: torch.Tensor  # int64 [B, M]
    mover_dir: torch.Tensor  # int64 [B, M] +1 / -1
    mover_wait: torch.Tensor  # int64 [B, M] ticks until it moves again (0: this tick)
    # int64 [B] the key of the env's episode: its stochastic movers' draws are hashes of it,
    # the tick and the slot (`world/draws.py` `tick_draw`); each reset takes the next one
    draw_key: torch.Tensor

    def clone(self) -> WorldState:
        return WorldState(**{f.name: getattr(self, f.name).clone() for f in fields(self)})


STATE_FIELDS = tuple(f.name for f in fields(WorldState))


@dataclass(frozen=True)
class Observation:
    """The robot's pose and readings; per-cell features come from `World.features`."""

    cell: torch.Tensor
    heading: torch.Tensor
    sensors: torch.Tensor
    prev_sensors: torch.Tensor
    # int64 [B] `mover_ahead` (World.predict_ahead): 0 no mover on or next to the cell ahead,
    # 1 moving forward collides with one this tick, 2 movers there but forward is clear.
    # None when the world does not predict (no encoder asks for it).
    mover_ahead: torch.Tensor | None = None


@dataclass(frozen=True)
class StepResult:
    obs: Observation  # after auto-reset: what the agent acts on next
    next_obs: Observation  # before auto-reset: the tick's true successor (for bootstrapping)
    terminated: torch.Tensor  # bool [B]
    truncated: torch.Tensor  # bool [B]
    outcome: torch.Tensor  # int64 [B]: RUNNING, SUCCESS, COLLISION, TIMEOUT
    collided: torch.Tensor  # bool [B] (also when collisions do not end the episode)
    episode_steps: torch.Tensor  # int64 [B] ticks of the episode including this one
    # the movers' (at, direction, wait) `[B, M]` after the tick, before the auto-reset
    next_movers: tuple[torch.Tensor, torch.Tensor, torch.Tensor]

    @property
    def done(self) -> torch.Tensor:
        """`terminated | truncated`: the envs the step reset."""
        return self.terminated | self.truncated
