"""Structured-config schemas for hybridq, registered in Hydra's ConfigStore.

Pattern (Hydra 1.3, "structured config as schema in the defaults list"): `conf/config.yaml`
lists `config_schema` first in its defaults list, so the dataclass `Config` below is the base the
YAML files merge into. `Config.env` is typed `EnvConfig` and `Config.agent` is typed `AgentConfig`,
so whatever `conf/env/*.yaml`, `conf/agent/*.yaml`, `conf/experiment/*.yaml` or the command line
put there is checked against the dataclasses: an unknown key or a value of the wrong type fails at
compose time with OmegaConf's own message (wrapped by Hydra), before any work starts. Only
`config_schema` is stored: the group files need no schema of their own, so `--help` lists no
schema entry as a group choice.

Enumerated keys (`agent.reward`, `agent.name`, `backend`, ...) are typed with the Enum of the
module that owns the choice, so OmegaConf rejects `agent.reward=foo` at compose time, naming the
allowed values. `validate(cfg)` checks what types cannot (ranges, pairs, keys added with `+`) and
the same choices on plain mappings (a checkpoint's saved config), raising `ConfigError` with a
one-line message naming the key.

`register_configs()` runs at import: the entry point must import this module before its
`@hydra.main` function is called (otherwise `config_schema` is unknown to the defaults list).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import MISSING as MISSING_FACTORY
from dataclasses import dataclass, field, fields
from enum import Enum
from typing import Any

from hydra import compose, initialize_config_dir
from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, DictConfig, ListConfig, OmegaConf

from hybridq.conf import CONF_DIR
from hybridq.learning.choices import (
    AGENTS,
    BLIND_MOVES,
    DANGER_SOURCES,
    FEATURES,
    REWARD_SCHEMES,
    AgentName,
    BlindMove,
    DangerSource,
    Feature,
    RewardScheme,
)
from hybridq.maps.choices import (
    ACTION_NAMES_ABSOLUTE,
    MOVER_AXES,
    MOVER_DIRECTIONS,
    MOVER_KINDS,
    MoverAxis,
    MoverKindName,
    RegionAction,
)
from hybridq.planning.choices import RULES, FreeSpaceRule
from hybridq.world.choices import (
    ACTION_SETS,
    BACKENDS,
    DEFAULT_BACKEND,
    MOVER_PHASES,
    STYLES,
    ActionSet,
    Backend,
    MoverPhase,
)

# Enumerated values (SPEC 2-7) are each defined once, by the layer that owns the choice, in its
# numpy-free choices.py (maps/, planning/, world/, learning/): the schema types below are their
# Enums, so OmegaConf checks them at compose time, and validate() checks plain mappings (e.g. a
# checkpoint's saved config) against the same tuples.

# Seeds: torch.manual_seed takes [-2**63, 2**64 - 1]; evaluation seeds its own stream with
# seed + EVAL_SEED_OFFSET, so a training seed must leave room for that.
TORCH_SEED_RANGE = (-(2**63), 2**64 - 1)
EVAL_SEED_OFFSET = 1_000_003
# the periodic evaluations' (they pick the kept table: not on the final evaluation's phases)
PERIODIC_EVAL_SEED_OFFSET = EVAL_SEED_OFFSET - 1
TRAIN_SEED_RANGE = (TORCH_SEED_RANGE[0], TORCH_SEED_RANGE[1] - EVAL_SEED_OFFSET)
# What `objective` may name: the eval.json metrics main() can return to a sweeper.
OBJECTIVES = (
    "success_rate", "collision_rate", "timeout_rate", "mean_steps", "mean_return",
    "optimality_ratio",
)  # fmt: skip

# Counts (envs, episodes, steps, maps ...) fit the int64 tensors and counters with room to add;
# torch takes a thread count as a C int, and more threads than this are a slip.
MAX_COUNT = 2**62
MAX_THREADS = 1024
# A generated world's shuttles: at most this many are asked for (each one is placed across the
# route where it fits, so more than a route's length place no more).
MAX_MOVERS = 256

# eps_start defaults (SPEC 7): 1.0, except 0.8 for the hybrid on maps with movers (tables 4.6-4.7).
EPS_START_DEFAULT = 1.0
EPS_START_HYBRID_DYNAMIC = 0.8


class ConfigError(ValueError):
    """A config value that has the right type but is not allowed; the message names the key."""


# --------------------------------------------------------------------------------------------
# Schemas
# --------------------------------------------------------------------------------------------


@dataclass
class MoverConfig:
    # shuttle | pausing | random_walk | loop (maps/movers.py)
    kind: MoverKindName = MoverKindName.shuttle
    cell: list[int] = MISSING  # [row, col] of the mover's configured start
    # shuttle, pausing:
    axis: MoverAxis = MoverAxis.h  # h: moves along the row (changes column) | v: changes row
    direction: int = 1  # +1 | -1: initial direction (used by mover_phase: fixed)
    patrol: list[int] | None = None  # [lo, hi] of the moving coordinate; None: maximal free run
    # random_walk: [row0, col0, row1, col1], the box it walks in (inclusive); None: the grid
    area: list[int] | None = None
    # loop: [[r, c], ...] the corners of its closed route (`direction` 1: in this order)
    waypoints: list[list[int]] | None = None
    # any kind: stays put with this probability each moving tick (None: 0.25 for pausing, else 0)
    pause: float | None = None
    period: int = 1  # moves on every period-th tick


@dataclass
class RegionConfig:
    rows: list[int] = MISSING  # [first, last] row, inclusive
    cols: list[int] = MISSING  # [first, last] column, inclusive
    action: RegionAction = MISSING  # absolute6 action taken there: up | down | left | right | ...


@dataclass
class EnvConfig:
    name: str = MISSING  # short name, used in logs and run folders
    map: str = MISSING  # a shipped map name or a path (plain text or Moving AI .map)
    scen: str | None = None  # Moving AI .scen file (start/goal pairs)
    scen_lines: list[int] = field(default_factory=lambda: [0])  # which .scen lines to use
    start: list[int] | None = None  # [row, col]; None: the map's S
    goal: list[int] | None = None  # [row, col]; None: the map's G
    movers: list[MoverConfig] = field(default_factory=list)
    regions: list[RegionConfig] = field(default_factory=list)
    start_heading: int = 0  # 0 east, 1 north, 2 west, 3 south
    max_steps: int | None = None  # None: 4*H*W
    collision_ends_episode: bool = True
    mover_phase: MoverPhase = MoverPhase.random  # random | fixed
    # map: generated (env=generated): seeded worlds, hybridq/world/generator.py
    num_maps: int = 512  # how many worlds
    size: list[int] = field(default_factory=lambda: [8, 48])  # [min, max] rows and columns
    styles: list[str] = field(default_factory=lambda: list(STYLES))  # in turn, per world
    mover_count: list[int] = field(default_factory=lambda: [1, 6])  # [min, max] per world
    # each placed mover's kind, drawn with these weights (maps/choices.py MOVER_KINDS)
    mover_kinds: dict[str, float] = field(
        default_factory=lambda: {k: float(k == "shuttle") for k in MOVER_KINDS}
    )
    mover_along: float = 0.0  # the share of them turned to run along the route (head-on)
    # the share of worlds whose movers are formations instead (world/formations.py: packs,
    # head-on stretches, long crossings), `mover_count` of them
    formations: float = 0.0
    world_seed: int = 0  # the worlds' seed (the run's `seed` leaves them as they are)
    # map: multi (env=multi): the scenarios of several env configs, trained together
    members: list[str] = field(default_factory=list)


@dataclass
class AgentConfig:
    name: AgentName = MISSING  # q | hybrid | regions
    features: list[Feature] = MISSING  # from FEATURES
    actions: ActionSet = ActionSet.relative5  # relative5 | absolute6
    turn_moves: bool = True
    reward: RewardScheme = RewardScheme.unit  # unit | area | unit_guided | unit_safe | shaped
    alpha: float = 0.1
    gamma: float = 1.0
    eps_start: float | None = None  # None: 1.0, except 0.8 for hybrid on maps with movers
    eps_end: float = 0.05
    episodes: int = 10000
    danger_threshold: int = 1  # hybrid: max(sensors) >= this -> Q-table (regions uses 2)
    # which readings count as danger: any (the report) | movers (readings the known static map
    # does not explain, i.e. a mover is the first thing a ray hits)
    danger_source: DangerSource = DangerSource.any
    free_space: FreeSpaceRule = FreeSpaceRule.rejoin  # hybrid: nearest_node (report) | rejoin
    learn_guided: bool = False
    # hybrid: a guided turn or step back into a mover's lane (a cell no sensor covers): take
    # it (the report) | table (the Q-table decides)
    blind_moves: BlindMove = BlindMove.take
    progress_bins: int = 4


@dataclass
class Config:
    env: EnvConfig = MISSING
    agent: AgentConfig = MISSING
    seed: int = 0
    num_envs: int = 256
    num_threads: int = 1
    # the training tick: fused (one compiled loop over envs, numba) | torch (tensor ops); the
    # two give bit-identical runs (tests/test_fused.py)
    backend: Backend = Backend(DEFAULT_BACKEND)
    log_every: int = 100  # episodes between logging points (TensorBoard, q_delta)
    checkpoint_every: int = 1000  # episodes between checkpoints
    # and at least this much training time between two periodic ones (0: every checkpoint_every)
    checkpoint_min_seconds: float = 1.0
    eval_episodes: int = 200
    eval_every: int = 1000  # episodes between greedy evaluations during training (0: none)
    periodic_eval_episodes: int = 200  # greedy episodes of each of those evaluations
    keep_best: bool = True  # the run's table: that of the best periodic evaluation
    settle_evals: int = 3  # stop once this many periodic evaluations in a row beat none (0: off)
    resume: str | None = None  # a run folder to continue from
    progress_bar: bool = True
    plots: bool = True  # write plots/ (curves, route picture) at the end of training
    objective: str = "success_rate"  # what main() returns for sweepers


def register_configs() -> None:
    """Store the schemas in Hydra's ConfigStore (idempotent; runs at import)."""
    cs = ConfigStore.instance()
    # Only the primary schema: `Config.env`/`Config.agent` are typed, so group files are checked
    # without naming a schema, and `--help` offers no schema entries as group choices.
    cs.store(name="config_schema", node=Config)


register_configs()


def plain_config(cfg: Any) -> dict:
    """A config as plain Python (Enum values as their strings: checkpoints and JSON hold no
    hybridq classes, so `torch.load(weights_only=True)` reads them)."""
    return OmegaConf.to_container(cfg, resolve=True, enum_to_str=True)


def _bool_keys() -> list[str]:
    out = []
    for prefix, schema in (("", Config), ("env.", EnvConfig), ("agent.", AgentConfig)):
        out += [prefix + f.name for f in fields(schema) if f.type in ("bool", bool)]
    return out


BOOL_KEYS = tuple(_bool_keys())


def check_bool_overrides(overrides: Sequence[str]) -> None:
    """Refuse a number other than 0 or 1 for a true/false key: OmegaConf would take `-1`, `2`
    or `'7'` as true without a word. (Overrides Hydra cannot parse are left to Hydra.)"""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    parser = OverridesParser.create()
    for text in overrides:
        key = text.split("=", 1)[0].lstrip("+~")
        if key not in BOOL_KEYS or "=" not in text:
            continue
        try:
            value = parser.parse_override(text).value()
        except Exception:  # Hydra reports bad syntax when it composes
            continue
        number = value if isinstance(value, int | float) and not isinstance(value, bool) else None
        if isinstance(value, str) and value.strip().lstrip("+-").isdigit():
            number = int(value)
        if number is not None and number not in (0, 1):
            raise ConfigError(f"{key}: {value!r} is not allowed; give true or false")


def compose_config(overrides: Sequence[str] = ()) -> DictConfig:
    """Compose `conf/config.yaml` with command-line style overrides, outside a Hydra app.

    For tests, notebooks and tools. Fails with Hydra's error on an unknown key or wrong type
    (`ConfigError` for a number other than 0 or 1 given to a true/false key).
    Must not be called while another Hydra instance is initialized (e.g. inside `@hydra.main`).
    """
    check_bool_overrides(overrides)
    with initialize_config_dir(version_base="1.3", config_dir=str(CONF_DIR)):
        return compose(config_name="config", overrides=list(overrides))


# --------------------------------------------------------------------------------------------
# Validation of values the types cannot check
# --------------------------------------------------------------------------------------------


def _get(cfg: Any, key: str) -> Any:
    return cfg.get(key) if isinstance(cfg, dict | DictConfig) else getattr(cfg, key)


def _choice(key: str, value: Any, allowed: Iterable[Any]) -> None:
    allowed = tuple(allowed)
    if value not in allowed:
        names = ", ".join(str(a) for a in allowed)
        raise ConfigError(f"{key}: {value!r} is not allowed; choose one of: {names}")


def _pair(key: str, value: Any) -> None:
    if value is not None and len(value) != 2:
        raise ConfigError(f"{key}: expected a pair [a, b], got {list(value)}")


def _count(key: str, value: Any, low: int, high: int = MAX_COUNT) -> None:
    """An integer setting in [low, high] (`high`: what the int64 counters and tensors hold)."""
    if value is not None and not low <= value <= high:
        top = "2**62" if high == MAX_COUNT else str(high)
        raise ConfigError(f"{key}: {value} is not allowed; must be in [{low}, {top}]")


def _at_least(key: str, value: Any, low: float) -> None:
    if value is not None and not value >= low:  # (NaN fails too)
        raise ConfigError(f"{key}: {value} is not allowed; must be >= {low}")


def _in_range(key: str, value: Any, low: float, high: float, low_open: bool = False) -> None:
    ok = (low < value if low_open else low <= value) and value <= high
    if not ok:
        bracket = "(" if low_open else "["
        raise ConfigError(f"{key}: {value} is not allowed; must be in {bracket}{low}, {high}]")


def check_seed(key: str, value: int, allowed: tuple[int, int] = TORCH_SEED_RANGE) -> None:
    """Refuse a seed the random generators cannot take (instead of an overflow deep inside)."""
    low, high = allowed
    if not low <= int(value) <= high:
        raise ConfigError(
            f"{key}: {value} is not allowed; must be in [{low}, {high}] (the range "
            "torch.manual_seed takes"
            + (
                f", less the evaluation seed offset {EVAL_SEED_OFFSET})"
                if high < 2**64 - 1
                else ")"
            )
        )


# Keys each kind of env config reads (`world/env_configs.py`); a key another kind would ignore
# is refused when set away from its default, so that it never silently means nothing.
GENERATED_KEYS = (
    "num_maps", "size", "styles", "mover_count", "mover_kinds", "mover_along", "formations",
    "world_seed",
)  # fmt: skip
SCENARIO_KEYS = ("scen", "scen_lines", "start", "goal", "movers", "regions")
# The smallest rows and columns (`env.size[0]`) at which each generated style laid out every
# world tried (thousands: a start and a goal half the map apart, a mover across the route); one
# less fails some (tests/test_bad_input.py keeps one such world per style).
STYLE_MIN_SIZE = {"rooms": 6, "aisles": 5, "scatter": 6, "open": 6, "maze": 7}
_ENV_DEFAULTS = {
    f.name: f.default_factory() if f.default_factory is not MISSING_FACTORY else f.default
    for f in fields(EnvConfig)
}


def _plain_value(value: Any) -> Any:
    if isinstance(value, DictConfig | ListConfig):
        return OmegaConf.to_container(value, resolve=True, enum_to_str=True)
    if isinstance(value, list | tuple):
        return [_plain_value(v) for v in value]
    return value.value if isinstance(value, Enum) else value


def _set_keys(env: Any, keys: Iterable[str]) -> list[str]:
    """Those of `keys` that `env` sets away from `EnvConfig`'s defaults (absent keys: unset)."""
    present = env.keys() if isinstance(env, dict | DictConfig) else [f.name for f in fields(env)]
    return [
        k for k in keys if k in present and _plain_value(_get(env, k)) != _ENV_DEFAULTS[k]
    ]  # fmt: skip


def env_config_names() -> list[str]:
    """The env configs in `conf/env/` (the names env=multi's members may take)."""
    return sorted(p.stem for p in (CONF_DIR / "env").glob("*.yaml"))


def member_env_configs(env: Any, prefix: str = "env") -> list[tuple[str, dict]]:
    """env=multi's members as (name, the plain mapping of `conf/env/NAME.yaml`); `ConfigError`
    for a name that is no env config, or multi itself."""
    names, out = env_config_names(), []
    for k, name in enumerate(_plain_value(_get(env, "members")) or []):
        where = f"{prefix}.members[{k}]"
        if name == "multi":
            raise ConfigError(f"{where}: env=multi cannot list itself")
        if not isinstance(name, str) or name not in names:
            raise ConfigError(
                f"{where}: {name!r} is no env config; choose from: {', '.join(names)}"
            )
        data = OmegaConf.to_container(OmegaConf.load(CONF_DIR / "env" / f"{name}.yaml"))
        out.append((name, data if isinstance(data, dict) else {}))
    return out


def _check_used_keys(env: Any, prefix: str) -> None:
    """Refuse keys the env's kind ignores (set away from their defaults)."""
    kind = _get(env, "map")
    if kind == "multi":
        ignored = _set_keys(env, (*SCENARIO_KEYS, "start_heading", *GENERATED_KEYS))
        if ignored:
            raise ConfigError(
                f"{prefix}.{ignored[0]}: not used by env=multi, whose scenarios are each "
                "member's own (conf/env/NAME.yaml); set it in a member's config, or train "
                "on that env alone"
            )
        return
    if kind != "generated":
        ignored = _set_keys(env, GENERATED_KEYS)
        if ignored:
            raise ConfigError(
                f"{prefix}.{ignored[0]}: only used by env=generated (env.map is {kind!r})"
            )
    else:
        ignored = _set_keys(env, SCENARIO_KEYS)
        if ignored:
            raise ConfigError(
                f"{prefix}.{ignored[0]}: not used by env=generated, which lays out its own "
                "worlds, starts, goals and movers"
            )
    if _set_keys(env, ("members",)):
        raise ConfigError(f"{prefix}.members: only used by env=multi (env.map is {kind!r})")
    if _get(env, "scen") is None and _set_keys(env, ("scen_lines",)):
        raise ConfigError(f"{prefix}.scen_lines: only used with env.scen (a Moving AI .scen file)")


def validate_env(env: Any, prefix: str = "env") -> None:
    """Check the enumerated and ranged values of an env config (mapping or dataclass)."""
    _choice(f"{prefix}.mover_phase", _get(env, "mover_phase"), MOVER_PHASES)
    _choice(f"{prefix}.start_heading", _get(env, "start_heading"), range(4))
    _pair(f"{prefix}.start", _get(env, "start"))
    _pair(f"{prefix}.goal", _get(env, "goal"))
    _count(f"{prefix}.max_steps", _get(env, "max_steps"), 1)
    if len(_get(env, "scen_lines")) == 0:
        raise ConfigError(f"{prefix}.scen_lines: must list at least one line index")
    if _get(env, "map") == "generated":
        _count(f"{prefix}.num_maps", _get(env, "num_maps"), 1)
        _pair(f"{prefix}.size", _get(env, "size"))
        _pair(f"{prefix}.mover_count", _get(env, "mover_count"))
        lo, hi = _get(env, "size")
        if not 5 <= lo <= hi <= 256:
            raise ConfigError(f"{prefix}.size: [{lo}, {hi}] must satisfy 5 <= min <= max <= 256")
        lo, hi = _get(env, "mover_count")
        if not 0 <= lo <= hi <= MAX_MOVERS:
            raise ConfigError(
                f"{prefix}.mover_count: [{lo}, {hi}] must satisfy 0 <= min <= max <= {MAX_MOVERS}"
            )
        styles = list(_get(env, "styles"))
        if not styles:
            raise ConfigError(f"{prefix}.styles: list at least one of {', '.join(STYLES)}")
        for k, s in enumerate(styles):
            _choice(f"{prefix}.styles[{k}]", s, STYLES)
        smallest = _get(env, "size")[0]
        for s in dict.fromkeys(styles):
            if smallest < STYLE_MIN_SIZE[s]:
                raise ConfigError(
                    f"{prefix}.size: {s} worlds need at least {STYLE_MIN_SIZE[s]} rows and "
                    f"columns, not {smallest} (raise env.size[0], or drop {s} from env.styles)"
                )
        kinds = dict(_get(env, "mover_kinds") or {})
        for k, weight in kinds.items():
            _choice(f"{prefix}.mover_kinds", k, MOVER_KINDS)
            if not isinstance(weight, int | float) or weight < 0:
                raise ConfigError(f"{prefix}.mover_kinds.{k}: {weight!r} is not a weight >= 0")
        if not kinds or sum(kinds.values()) <= 0:
            raise ConfigError(
                f"{prefix}.mover_kinds: give one kind a weight > 0, e.g. {{shuttle: 1}}"
            )
        along = _get(env, "mover_along")
        if along is not None and not 0 <= along <= 1:
            raise ConfigError(f"{prefix}.mover_along: {along} is not a share in [0, 1]")
        share = _get(env, "formations")
        if share is not None and not 0 <= share <= 1:
            raise ConfigError(f"{prefix}.formations: {share} is not a share in [0, 1]")
        world_seed = _get(env, "world_seed")
        if world_seed is not None and world_seed < 0:
            raise ConfigError(f"{prefix}.world_seed: {world_seed} is not allowed; must be >= 0")
    if _get(env, "map") == "multi":
        if not list(_get(env, "members")):
            raise ConfigError(
                f"{prefix}.members: env=multi needs env configs, e.g. [dynamic35, static8]"
            )
        member_env_configs(env, prefix)
    _check_used_keys(env, prefix)
    for k, mv in enumerate(_get(env, "movers")):
        where = f"{prefix}.movers[{k}]"
        _choice(f"{where}.axis", _get(mv, "axis"), MOVER_AXES)
        _choice(f"{where}.direction", _get(mv, "direction"), MOVER_DIRECTIONS)
        _pair(f"{where}.cell", _get(mv, "cell"))
        _pair(f"{where}.patrol", _get(mv, "patrol"))
        _choice(f"{where}.kind", _get(mv, "kind") or "shuttle", MOVER_KINDS)
        pause, period = _get(mv, "pause"), _get(mv, "period")
        if pause is not None and not 0 <= pause < 1:
            raise ConfigError(f"{where}.pause: {pause} is not a probability in [0, 1)")
        if period is not None and (isinstance(period, bool) or int(period) != period or period < 1):
            raise ConfigError(f"{where}.period: {period} is not a positive integer")
    for k, rg in enumerate(_get(env, "regions")):
        where = f"{prefix}.regions[{k}]"
        _choice(f"{where}.action", _get(rg, "action"), ACTION_NAMES_ABSOLUTE)
        _pair(f"{where}.rows", _get(rg, "rows"))
        _pair(f"{where}.cols", _get(rg, "cols"))


def validate_agent(agent: Any, prefix: str = "agent") -> None:
    """Check the enumerated and ranged values of an agent config (mapping or dataclass)."""
    _choice(f"{prefix}.name", _get(agent, "name"), AGENTS)
    _choice(f"{prefix}.actions", _get(agent, "actions"), tuple(ACTION_SETS))
    _choice(f"{prefix}.reward", _get(agent, "reward"), REWARD_SCHEMES)
    _choice(f"{prefix}.free_space", _get(agent, "free_space"), RULES)
    _choice(f"{prefix}.danger_source", _get(agent, "danger_source"), DANGER_SOURCES)
    if _get(agent, "blind_moves") is not None:  # configs saved before the key existed lack it
        _choice(f"{prefix}.blind_moves", _get(agent, "blind_moves"), BLIND_MOVES)
    features = list(_get(agent, "features"))
    if not features:
        names = ", ".join(FEATURES)
        raise ConfigError(f"{prefix}.features: must list at least one of: {names}")
    for k, name in enumerate(features):
        _choice(f"{prefix}.features[{k}]", name, FEATURES)
    duplicates = sorted({f for f in features if features.count(f) > 1})
    if duplicates:
        raise ConfigError(f"{prefix}.features: duplicated feature(s): {', '.join(duplicates)}")
    _in_range(f"{prefix}.alpha", _get(agent, "alpha"), 0.0, 1.0, low_open=True)
    _in_range(f"{prefix}.gamma", _get(agent, "gamma"), 0.0, 1.0)
    eps_start = _get(agent, "eps_start")
    if eps_start is not None:
        _in_range(f"{prefix}.eps_start", eps_start, 0.0, 1.0, low_open=True)
    _in_range(f"{prefix}.eps_end", _get(agent, "eps_end"), 0.0, 1.0)
    _count(f"{prefix}.episodes", _get(agent, "episodes"), 1)
    _choice(f"{prefix}.danger_threshold", _get(agent, "danger_threshold"), range(5))
    _count(f"{prefix}.progress_bins", _get(agent, "progress_bins"), 1)


def _check_keys(node: Any, schema: type, prefix: str) -> None:
    """Reject keys the schema does not have: Hydra lets `+key=value` add them past the schema."""
    if not isinstance(node, dict | DictConfig):
        return
    known = [f.name for f in fields(schema)]
    for key in node.keys():
        if key not in known and not (prefix == "" and key == "hydra"):
            where = f"{prefix}{key}"
            raise ConfigError(f"{where}: unknown key; {schema.__name__} has: {', '.join(known)}")


def check_keys(cfg: Any) -> None:
    """Raise `ConfigError` for any key outside the `Config` schema (e.g. added by `+agent.x=1`)."""
    _check_keys(cfg, Config, "")
    env, agent = _get(cfg, "env"), _get(cfg, "agent")
    _check_keys(env, EnvConfig, "env.")
    _check_keys(agent, AgentConfig, "agent.")
    for group, schema in (("movers", MoverConfig), ("regions", RegionConfig)):
        for k, item in enumerate(_get(env, group) or ()):
            _check_keys(item, schema, f"env.{group}[{k}].")


def validate(cfg: Any) -> None:
    """Check what the schema's types cannot: enumerated strings, ranges, pairs, added keys.

    Raises `ConfigError` with a one-line message naming the key (e.g. `agent.reward`) and the
    allowed values. Accepts a composed `DictConfig` (or any object with `env` and `agent`).
    """
    check_keys(cfg)
    env, agent = _get(cfg, "env"), _get(cfg, "agent")
    validate_env(env)
    validate_agent(agent)
    if _get(agent, "name") == "regions":
        if _get(env, "map") == "multi":
            members = member_env_configs(env)
            if not any(data.get("regions") for _, data in members):
                raise ConfigError(
                    "agent.name: 'regions' needs env.regions, but none of env=multi's members "
                    f"({', '.join(name for name, _ in members)}) lists any"
                )
        elif len(_get(env, "regions")) == 0:
            raise ConfigError(
                f"agent.name: 'regions' needs env.regions, but env {_get(env, 'name')!r} lists none"
            )
    if _get(agent, "name") == "regions" and _get(agent, "actions") != "absolute6":
        raise ConfigError(
            f"agent.actions: 'regions' takes its regions' up/down/left/right actions, so it "
            f"needs absolute6, not {_get(agent, 'actions')!r}"
        )
    for key in ("num_envs", "log_every", "checkpoint_every", "eval_episodes"):
        _count(key, _get(cfg, key), 1)
    _count("num_threads", _get(cfg, "num_threads"), 1, MAX_THREADS)
    _count("eval_every", _get(cfg, "eval_every"), 0)
    # (None: a config saved before the key existed)
    _at_least("checkpoint_min_seconds", _get(cfg, "checkpoint_min_seconds"), 0)
    _count("periodic_eval_episodes", _get(cfg, "periodic_eval_episodes"), 1)
    _count("settle_evals", _get(cfg, "settle_evals"), 0)
    check_seed("seed", _get(cfg, "seed"), TRAIN_SEED_RANGE)
    if _get(cfg, "objective") is not None:  # configs saved before the key existed lack it
        _choice("objective", _get(cfg, "objective"), OBJECTIVES)
    if _get(cfg, "backend") is not None:  # configs saved before the key existed lack it
        _choice("backend", _get(cfg, "backend"), BACKENDS)


def resolved_eps_start(agent_cfg: Any, has_movers: bool) -> float:
    """`agent.eps_start`, or its default when None: 1.0, but 0.8 for the hybrid on a map with
    movers (SPEC 7, report tables 4.6-4.7)."""
    eps_start = _get(agent_cfg, "eps_start")
    if eps_start is not None:
        return float(eps_start)
    if _get(agent_cfg, "name") == "hybrid" and has_movers:
        return EPS_START_HYBRID_DYNAMIC
    return EPS_START_DEFAULT
