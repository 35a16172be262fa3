"""From an env config (`conf/env/*.yaml`, SPEC 2 and 9) to the scenarios the world runs.

`scenario_from_env_config(cfg)` takes the `env` node of a composed config (a DictConfig), a plain
mapping or an `EnvConfig` dataclass, and returns one Scenario for a plain map, or one per selected
`.scen` line (plus an explicit start/goal pair if given) for a Moving AI map. Every problem is a
`MapError` naming the file or the config key.

`load_env_yaml(name)` reads `conf/env/NAME.yaml` as a plain dict (for tests and tools that do not
compose a whole Hydra config).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, ListConfig, OmegaConf

from hybridq.conf import CONF_DIR
from hybridq.maps.scenario import (
    MapError,
    Scenario,
    is_movingai,
    load_movingai_scenarios,
    make_scenario,
    parse_plain_map,
    read_map_text,
    resolve_map_path,
    resolve_scen_path,
)
from hybridq.world.choices import STYLES
from hybridq.world.generator import generate_scenarios

ENV_CONF_DIR = CONF_DIR / "env"
MISSING_VALUE = "???"

_DEFAULTS: dict[str, Any] = {
    "name": None,
    "scen": None,
    "scen_lines": [0],
    "start": None,
    "goal": None,
    "movers": [],
    "regions": [],
    "start_heading": 0,
}


def _plain(value: Any) -> Any:
    """OmegaConf containers, dataclasses and nested mappings/sequences as plain python."""
    if isinstance(value, DictConfig | ListConfig):
        return OmegaConf.to_container(value, resolve=True)
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return OmegaConf.to_container(OmegaConf.structured(value), resolve=True)
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    return value


def _cell(value: Any, key: str) -> tuple[int, int] | None:
    if value is None:
        return None
    try:
        r, c = (int(v) for v in value)
    except (TypeError, ValueError):
        raise MapError(f"{key}: must be [row, col], not {value!r}") from None
    return r, c


def generated_scenarios(cfg: Any, worlds: list[int] | None = None) -> list[Scenario]:
    """The worlds of an env=generated config (all, or those numbered `worlds`)."""
    env = dict(_DEFAULTS)
    env.update(_plain(cfg))
    kinds = env.get("mover_kinds")
    return generate_scenarios(
        int(env.get("num_maps", 64)),
        size=tuple(env.get("size", (12, 40))),
        styles=tuple(env.get("styles", STYLES)),
        movers=tuple(env.get("mover_count", (1, 4))),
        mover_kinds=dict(kinds) if kinds else None,
        mover_along=float(env.get("mover_along") or 0.0),
        formations=float(env.get("formations") or 0.0),
        seed=int(env.get("world_seed", 0)),
        start_heading=int(env["start_heading"]),
        worlds=worlds,
    )


def scenario_from_env_config(cfg: Any) -> list[Scenario]:
    """The scenarios of an env config (keys of `hybridq.config.schema.EnvConfig`)."""
    env = dict(_DEFAULTS)
    env.update(_plain(cfg))
    map_name = env.get("map")
    if map_name in (None, "", MISSING_VALUE):
        raise MapError("env.map: not set; pass env.map=NAME (a shipped map) or a .map file path")
    movers = list(env["movers"] or [])
    regions = list(env["regions"] or [])
    start_heading = int(env["start_heading"])
    start = _cell(env["start"], "env.start")
    goal = _cell(env["goal"], "env.goal")

    if map_name == "generated":
        return generated_scenarios(env)
    if map_name == "multi":
        members = list(env.get("members") or [])
        if not members:
            raise MapError("env.members: env=multi needs env configs, e.g. [dynamic35, static8]")
        return [s for name in members for s in _member(str(name))]
    path = resolve_map_path(str(map_name))
    text = read_map_text(path)
    if is_movingai(text):
        return _movingai(env, path, movers, regions, start_heading, start, goal)

    if env["scen"] is not None:
        raise MapError(f"{path}: env.scen is for Moving AI maps; this is a plain map")
    name = env["name"] or path.stem
    blocked, map_start, map_goal, description = parse_plain_map(text, str(path))
    return [
        make_scenario(
            blocked,
            start or map_start,
            goal or map_goal,
            name=name,
            movers=movers,
            regions=regions,
            start_heading=start_heading,
            source=str(path),
            description=description,
        )
    ]


def _movingai(
    env: dict,
    path: Path,
    movers: list,
    regions: list,
    start_heading: int,
    start: tuple[int, int] | None,
    goal: tuple[int, int] | None,
) -> list[Scenario]:
    if (start is None) != (goal is None):
        raise MapError(f"{path}: env.start and env.goal must be given together for a Moving AI map")
    scen = None if env["scen"] is None else resolve_scen_path(env["scen"])
    lines = [int(i) for i in (env["scen_lines"] or [])] if scen is not None else None
    if scen is not None and not lines:
        raise MapError(f"{scen}: env.scen_lines lists no line")
    starts_goals = [(start, goal)] if start is not None else None
    scenarios = load_movingai_scenarios(
        path,
        scen,
        lines,
        starts_goals=starts_goals,
        movers=movers,
        start_heading=start_heading,
    )
    if regions:  # load_movingai_scenarios takes no regions: rebuild with them (validated)
        scenarios = [
            make_scenario(
                s.blocked,
                s.start,
                s.goal,
                name=s.name,
                movers=movers,
                regions=regions,
                start_heading=start_heading,
                source=s.source,
            )
            for s in scenarios
        ]
    return scenarios


def _member(name: str) -> list[Scenario]:
    """The scenarios of one member of env=multi: a config in conf/env/ (not multi itself)."""
    if name == "multi":
        raise MapError("env.members: env=multi cannot list itself")
    try:
        return load_env(name)
    except FileNotFoundError as exc:
        raise MapError(f"env.members: {exc}") from None
    except MapError as exc:  # the member's own config: say which member
        raise MapError(f"env.members: {name}: {exc}") from None


def env_names() -> list[str]:
    """The env configs in `conf/env/`."""
    return sorted(p.stem for p in ENV_CONF_DIR.glob("*.yaml"))


def load_env_yaml(name: str) -> dict:
    """`conf/env/NAME.yaml` as a plain dict (`???` stays the string "???")."""
    path = ENV_CONF_DIR / f"{name}.yaml"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such env config (have: {', '.join(env_names())})")
    data = OmegaConf.to_container(OmegaConf.load(path), resolve=False)
    if not isinstance(data, dict):
        raise MapError(f"{path}: an env config must be a mapping")
    return data


def load_env(name: str, **overrides: Any) -> list[Scenario]:
    """The scenarios of `conf/env/NAME.yaml`, with optional key overrides."""
    env = load_env_yaml(name)
    env.update(overrides)
    return scenario_from_env_config(env)
