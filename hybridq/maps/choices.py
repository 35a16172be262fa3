"""The scenario's configurable choices, one definition each (numpy- and torch-free: the config
schema reads them).

Each tuple lists the allowed values; its StrEnum types the config key, so OmegaConf rejects any
other value at compose time (`hybridq/config/schema.py`).
"""

from __future__ import annotations

from enum import StrEnum

MOVER_AXES = ("h", "v")  # h: a mover changes column | v: changes row
MOVER_DIRECTIONS = (1, -1)  # a mover's initial step along its axis
MoverAxis = StrEnum("MoverAxis", {a: a for a in MOVER_AXES})  # typed config key
# A mover's kind (`maps/movers.py`): shuttle back and forth | a shuttle that pauses at random |
# a random walk inside an area | round a closed route of waypoints
MOVER_KINDS = ("shuttle", "pausing", "random_walk", "loop")
MoverKindName = StrEnum("MoverKindName", {k: k for k in MOVER_KINDS})  # typed config key
DEFAULT_PAUSE = 0.25  # a pausing mover's `pause` when the config gives none

# A region's action (the corridor regions agent), in absolute6 order
ACTION_NAMES_ABSOLUTE = ("up", "down", "left", "right", "turn_left", "turn_right")
RegionAction = StrEnum("RegionAction", {a: a for a in ACTION_NAMES_ABSOLUTE})  # typed config key
