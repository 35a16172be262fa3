"""The world's configurable choices, one definition each (torch-free: the config schema reads
them).

Each tuple lists the allowed values; its StrEnum types the config key, so OmegaConf rejects any
other value at compose time (`hybridq/config/schema.py`).
"""

from __future__ import annotations

from enum import StrEnum

# World.step and the training tick: compiled loops over the envs (world/fused_step.py,
# learning/fused_tick.py), or tensor ops (world/batched.py). Same numbers; fused is the default.
BACKENDS = ("fused", "torch")
DEFAULT_BACKEND = "fused"
MOVER_PHASES = ("random", "fixed")  # movers start at random or at their configured phase
STYLES = ("rooms", "aisles", "scatter", "open", "maze")  # env=generated: the worlds' styles
ACTION_SETS: dict[str, tuple[str, ...]] = {
    "relative5": ("forward", "backward", "turn_left", "turn_right", "wait"),
    "absolute6": ("up", "down", "left", "right", "turn_left", "turn_right"),
}

Backend = StrEnum("Backend", {b: b for b in BACKENDS})
ActionSet = StrEnum("ActionSet", {a: a for a in ACTION_SETS})
MoverPhase = StrEnum("MoverPhase", {p: p for p in MOVER_PHASES})
