"""Episode outcome codes shared by the world, the rewards and the records (SPEC 2, 8).

`outcome` tensors hold these int codes per env per tick; `OUTCOME_NAMES[code]` is the name.
"""

from __future__ import annotations

RUNNING = 0  # the episode goes on after this tick
SUCCESS = 1  # reached the goal (terminated)
COLLISION = 2  # hit a wall, static obstacle or mover (terminated, if collisions end episodes)
TIMEOUT = 3  # reached max_steps (truncated: bootstrapped, not terminal)

OUTCOME_NAMES: tuple[str, ...] = ("running", "success", "collision", "timeout")

__all__ = ["COLLISION", "OUTCOME_NAMES", "RUNNING", "SUCCESS", "TIMEOUT"]
