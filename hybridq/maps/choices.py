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

# A region's action (the corridor regions agent), in absolute6 order
ACTION_NAMES_ABSOLUTE = ("up", "down", "left", "right", "turn_left", "turn_right")
RegionAction = StrEnum("RegionAction", {a: a for a in ACTION_NAMES_ABSOLUTE})  # typed config key
