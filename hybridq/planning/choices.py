"""Planning's configurable choices, one definition each (numpy- and torch-free: the config
schema reads them).

The tuple lists the allowed values; its StrEnum types the config key, so OmegaConf rejects any
other value at compose time (`hybridq/config/schema.py`).
"""

from __future__ import annotations

from enum import StrEnum

# Where the direction field points off the A* path (`agent.free_space`): the nearest path node
# (the report) or the path ahead (rejoin).
RULES = ("nearest_node", "rejoin")
FreeSpaceRule = StrEnum("FreeSpaceRule", {r: r for r in RULES})  # typed config key
