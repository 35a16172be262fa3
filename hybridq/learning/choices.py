"""Learning's configurable choices, one definition each (torch-free: the config schema reads
them).

Each tuple lists the allowed values; its StrEnum types the config key, so OmegaConf rejects any
other value at compose time (`hybridq/config/schema.py`).
"""

from __future__ import annotations

from enum import StrEnum

AGENTS = ("q", "hybrid", "regions")
# hybrid: which readings send a tick to the table: any (the report), movers (readings the static
# map does not explain), threats (movers; for a guided step ahead, only those that can reach
# its cell this tick)
DANGER_SOURCES = ("any", "movers", "threats")
# hybrid: a guided move into a cell no sensor covers, on a mover's lane: take it (the report),
# let the table decide, avoid it (the move of least lane-safe cost to go instead), or avoid it
# and, where none is left, check the cell first (hold while a mover is at or beside it).
BLIND_MOVES = ("take", "table", "avoid", "check")
# State features (SPEC 3; learning/encoding.py gives each its radix and value).
FEATURES: tuple[str, ...] = (
    "position",
    "heading",
    "sensors",
    "prev_sensors",
    "goal_direction",
    "progress",
    "path_heading",
    "lane_ahead",
    "lane_here",
    "mover_ahead",
    "guide_move",
)
# Reward schemes (SPEC 5; learning/rewards.py gives each its columns).
REWARD_SCHEMES: tuple[str, ...] = ("unit", "area", "unit_guided", "unit_safe", "shaped")

AgentName = StrEnum("AgentName", {a: a for a in AGENTS})
DangerSource = StrEnum("DangerSource", {d: d for d in DANGER_SOURCES})
BlindMove = StrEnum("BlindMove", {m: m for m in BLIND_MOVES})
Feature = StrEnum("Feature", {f: f for f in FEATURES})
RewardScheme = StrEnum("RewardScheme", {s: s for s in REWARD_SCHEMES})
