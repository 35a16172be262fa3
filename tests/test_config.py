"""Structured configs (hybridq/config/schema.py) and the conf/ tree, composed with Hydra's compose
API.

Tests that compose the real `conf/` skip per missing `conf/env/<name>.yaml`. Schema tests compose
a copy of `conf/` in a temp dir where missing env files are replaced by small stubs, so they run
whatever the state of `conf/env/`.
"""

from __future__ import annotations

import re
import shutil
from enum import Enum
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hydra.core.config_store import ConfigStore
from hydra.errors import ConfigCompositionException, HydraException
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from hybridq.config import schema as hc
from hybridq.config.schema import (
    CONF_DIR,
    AgentConfig,
    Config,
    ConfigError,
    compose_config,
    resolved_eps_start,
    validate,
)

ENV_NAMES = ("corridor20", "static8", "static35", "dynamic5x16", "dynamic35", "movingai")
AGENT_NAMES = ("q", "hybrid", "regions")
COMPOSE_ERRORS = (HydraException, OmegaConfBaseException)

# ---------------------------------------------------------------------------------------------
# The report's parameter tables (chapter 4), written out literally. Rewards per table row:
# "Default reward" = step, "Obstacle reward" = collision, "Goal reward" = goal, "Preferred action
# reward" = guided. eps_end: table 4.1 says 0.2; the other tables name no final epsilon, so
# SPEC 7's 0.05 (marked below).
# ---------------------------------------------------------------------------------------------
SPEC_EPS_END = 0.05  # SPEC 7: "Part 2 names no final value: 0.05 there"
REPORT_TABLES: dict[str, dict] = {
    "4.1": {
        "alpha": 0.1,
        "eps_start": 1.0,
        "eps_end": 0.2,
        "episodes": 5000,
        "rewards": {"step": -1, "goal": 20, "collision": -10},
    },
    "4.2": {
        "alpha": 0.1,
        "eps_start": 1.0,
        "eps_end": SPEC_EPS_END,
        "episodes": 10000,
        "rewards": {"step": -1, "collision": -10, "goal": 20},
    },
    "4.3": {
        "alpha": 0.1,
        "eps_start": 1.0,
        "eps_end": SPEC_EPS_END,
        "episodes": 10000,
        "rewards": {"guided": 0, "step": -1, "collision": -10, "goal": 0},
    },
    "4.4": {
        "alpha": 0.1,
        "eps_start": 1.0,
        "eps_end": SPEC_EPS_END,
        "episodes": 10000,
        "rewards": {"guided": 0, "step": "-(H*W)+occupied", "collision": "-(H*W)", "goal": 0},
    },
    "4.5": {
        "alpha": 0.1,
        "eps_start": 1.0,
        "eps_end": SPEC_EPS_END,
        "episodes": 10000,
        "rewards": {"step": -1, "collision": -10, "goal": 20},
    },
    "4.6": {
        "alpha": 0.1,
        "eps_start": 0.8,
        "eps_end": SPEC_EPS_END,
        "episodes": 10000,
        "rewards": {"guided": 0, "step": "-(H*W)+occupied", "collision": "-(H*W)", "goal": 0},
    },
    "4.7": {
        "alpha": 0.1,
        "eps_start": 0.8,
        "eps_end": SPEC_EPS_END,
        "episodes": 10000,
        "rewards": {"guided": 0, "step": "-(H*W)+occupied", "collision": "-(H*W)", "goal": 0},
    },
}

# What each reward scheme name means (SPEC 6). `unit` has no guided entry: the tables using it
# (4.1, 4.2, 4.5) are for agents without guided ticks.
REWARD_SCHEME_VALUES: dict[str, dict] = {
    "unit": {"step": -1, "collision": -10, "goal": 20},
    "area": {"step": "-(H*W)+occupied", "collision": "-(H*W)", "goal": 0, "guided": 0},
    "unit_guided": {"step": -1, "collision": -10, "goal": 0, "guided": 0},
}

# experiment -> (table, env, agent)
EXPERIMENTS: dict[str, tuple[str, str, str]] = {
    "report_corridor20_regions": ("4.1", "corridor20", "regions"),
    "report_static8_q": ("4.2", "static8", "q"),
    "report_static8_hybrid": ("4.3", "static8", "hybrid"),
    "report_static35_q": ("4.2", "static35", "q"),  # the text: "Table 4.2 will be used"
    "report_static35_hybrid": ("4.4", "static35", "hybrid"),
    "report_dynamic5x16_q": ("4.5", "dynamic5x16", "q"),
    "report_dynamic5x16_hybrid": ("4.6", "dynamic5x16", "hybrid"),
    "report_dynamic35_hybrid": ("4.7", "dynamic35", "hybrid"),
    "report_dynamic35_q": ("4.5", "dynamic35", "q"),  # no q run in the report: table 4.5
}

# The report's settings besides the tables, per agent (SPEC 5, 7; Algorithms 2 and 3).
REPORT_AGENT_SETTINGS: dict[str, dict] = {
    "hybrid": {
        "features": ["heading", "sensors", "prev_sensors", "goal_direction", "progress"],
        "actions": "relative5",
        "free_space": "nearest_node",
        "learn_guided": False,
        "danger_threshold": 1,
        "gamma": 1.0,
    },
    "regions": {
        "features": ["position", "heading", "sensors", "prev_sensors"],
        "actions": "absolute6",
        "danger_threshold": 2,
        "gamma": 1.0,
    },
    "q": {
        "features": ["position", "heading", "sensors"],
        "actions": "relative5",
        "gamma": 1.0,
    },
}

# SPEC defaults of conf/agent/*.yaml
# The measured defaults (conf/agent/*.yaml; the report's settings are experiment=report_*).
AGENT_DEFAULTS: dict[str, dict] = {
    "q": {
        "features": ["position", "heading", "sensors"],
        "actions": "relative5",
        "reward": "unit_safe",
        "eps_start": None,
        "eps_end": 0.05,
        "episodes": 10000,
        "alpha": 0.1,
        "gamma": 1.0,
    },
    "hybrid": {
        "features": ["sensors", "guide_move", "lane_ahead", "lane_here", "mover_ahead"],
        "danger_source": "threats",
        "actions": "relative5",
        "reward": "shaped",
        "free_space": "rejoin",
        "blind_moves": "check",
        "eps_start": 1.0,
        "eps_end": 0.05,
        "episodes": 10000,
        "danger_threshold": 1,
        "learn_guided": True,
        "alpha": 0.1,
        "gamma": 0.99,
    },  # fmt: skip
    "regions": {
        "features": ["position", "heading", "sensors", "prev_sensors"],
        "actions": "absolute6",
        "reward": "shaped",
        "eps_start": None,
        "eps_end": 0.2,
        "episodes": 10000,
        "danger_threshold": 1,
        "alpha": 0.1,
        "gamma": 0.95,
    },
}

STUB_ENVS = {
    "corridor20": (
        "name: corridor20\nmap: corridor20\n"
        "movers:\n  - {cell: [10, 1], axis: v}\n  - {cell: [2, 10], axis: h, direction: -1}\n"
        "regions:\n  - {rows: [0, 19], cols: [0, 3], action: up}\n"
        "  - {rows: [0, 3], cols: [4, 19], action: right}\n"
    ),
    "static8": "name: static8\nmap: static8\n",
    "static35": "name: static35\nmap: static35\n",
    "dynamic5x16": "name: dynamic5x16\nmap: dynamic5x16\nmovers:\n  - {cell: [1, 4], axis: v}\n",
    "dynamic35": (
        "name: dynamic35\nmap: static35\n"
        "movers:\n  - {cell: [5, 6], axis: h}\n  - {cell: [7, 8], axis: v, patrol: [2, 9]}\n"
    ),
    "movingai": "name: movingai\nmap: ???\n",
}


def _compose(overrides=(), config_dir: Path = CONF_DIR, **kw) -> DictConfig:
    with initialize_config_dir(version_base="1.3", config_dir=str(config_dir)):
        return compose(config_name="config", overrides=list(overrides), **kw)


def _env_exists(name: str) -> bool:
    return (CONF_DIR / "env" / f"{name}.yaml").is_file()


def _require_envs(*names: str) -> None:
    missing = [n for n in names if not _env_exists(n)]
    if missing:
        pytest.skip(f"conf/env/{missing[0]}.yaml does not exist yet")


def _env_extra(env: str) -> list[str]:
    return ["env.map=arena.map"] if env == "movingai" else []


def _all_env_names() -> list[str]:
    found = {p.stem for p in (CONF_DIR / "env").glob("*.yaml")}
    return sorted(set(ENV_NAMES) | found)


@pytest.fixture(scope="module")
def stub_conf(tmp_path_factory) -> Path:
    """A copy of conf/ with stub env files standing in for the ones that do not exist yet."""
    root = tmp_path_factory.mktemp("conf_copy") / "conf"
    shutil.copytree(CONF_DIR, root)
    (root / "env").mkdir(exist_ok=True)
    for name, text in STUB_ENVS.items():
        path = root / "env" / f"{name}.yaml"
        if not path.exists():
            path.write_text(text)
    return root


# ---------------------------------------------------------------------------------------------
# Registration and default composition
# ---------------------------------------------------------------------------------------------


def test_schemas_registered_in_config_store():
    repo = ConfigStore.instance().repo
    assert "config_schema.yaml" in repo
    # no group schemas: they would show up in `--help` as env/agent choices
    assert "env" not in repo and "agent" not in repo
    hc.register_configs()  # idempotent
    assert "config_schema.yaml" in ConfigStore.instance().repo


def test_default_composition():
    _require_envs("dynamic35")
    cfg = _compose(return_hydra_config=True)
    assert cfg.hydra.runtime.choices.env == "dynamic35"
    assert cfg.hydra.runtime.choices.agent == "hybrid"
    assert cfg.env.name == "dynamic35"
    assert cfg.agent.name == "hybrid"
    assert OmegaConf.get_type(cfg) is Config
    assert OmegaConf.get_type(cfg.agent) is AgentConfig
    cfg = _compose()
    validate(cfg)


def test_default_composition_on_stub_conf(stub_conf):
    cfg = _compose(config_dir=stub_conf)
    assert cfg.env.name == "dynamic35"
    assert cfg.agent.name == "hybrid"
    assert OmegaConf.get_type(cfg) is Config
    assert OmegaConf.get_type(cfg.env) is hc.EnvConfig
    assert OmegaConf.get_type(cfg.env.movers[0]) is hc.MoverConfig
    assert (cfg.seed, cfg.num_envs, cfg.num_threads) == (0, 256, 1)
    assert "device" not in cfg  # nothing read it: CPU is the target
    assert (cfg.log_every, cfg.checkpoint_every, cfg.eval_episodes) == (100, 1000, 200)
    assert cfg.checkpoint_min_seconds == 1.0
    assert cfg.resume is None and cfg.progress_bar is True and cfg.objective == "success_rate"
    validate(cfg)


def test_hydra_run_and_sweep_dirs(stub_conf):
    cfg = _compose(config_dir=stub_conf, return_hydra_config=True)
    hydra = OmegaConf.to_container(cfg.hydra, resolve=False)
    # sub-second folder names: two runs started in the same second do not share a folder
    assert hydra["run"]["dir"] == "outputs/${now:%Y-%m-%d}/${now:%H-%M-%S-%f}"
    assert hydra["sweep"]["dir"] == "multirun/${now:%Y-%m-%d}/${now:%H-%M-%S-%f}"
    assert hydra["sweep"]["subdir"] == "${hydra.job.num}"
    assert hydra["job"]["chdir"] is False


def test_compose_config_helper():
    present = [n for n in ENV_NAMES if _env_exists(n) and n != "movingai"]
    if not present:
        pytest.skip("no conf/env/*.yaml exists yet")
    cfg = compose_config([f"env={present[0]}", "agent=q", "agent.episodes=7"])
    assert OmegaConf.get_type(cfg) is Config
    assert cfg.agent.name == "q" and cfg.agent.episodes == 7


@pytest.mark.parametrize("agent", AGENT_NAMES)
@pytest.mark.parametrize("env", _all_env_names())
def test_every_env_agent_composes(env, agent):
    _require_envs(env)
    cfg = _compose([f"env={env}", f"agent={agent}", *_env_extra(env)])
    assert cfg.agent.name == agent
    assert OmegaConf.get_type(cfg.env) is hc.EnvConfig
    if agent == "regions" and len(cfg.env.regions) == 0:
        with pytest.raises(ConfigError, match="agent.name"):
            validate(cfg)
    else:
        validate(cfg)


@pytest.mark.parametrize("agent", AGENT_NAMES)
def test_agent_defaults_follow_spec(stub_conf, agent):
    cfg = _compose([f"agent={agent}", "env=corridor20"], config_dir=stub_conf)
    got = OmegaConf.to_container(cfg.agent)
    for key, want in AGENT_DEFAULTS[agent].items():
        assert got[key] == want, f"agent={agent}: {key}"
    assert got["name"] == agent


# ---------------------------------------------------------------------------------------------
# Wrong keys and wrong types fail at compose time with Hydra/OmegaConf's own errors
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "override, key",
    [
        ("agent.alpah=0.1", "agent.alpah"),  # wrong key
        ("agent.alpha=fast", "agent.alpha"),  # wrong type
        ("num_envs=many", "num_envs"),
        ("agent.episodes=1.5", "agent.episodes"),
        ("agent.learn_guided=maybe", "agent.learn_guided"),
        ("env.start_heading=north", "env.start_heading"),
        ("env.movers=[{cell:[1,1],speed:2}]", "env.movers"),
        ("env.scen_lines=[first]", "env.scen_lines"),
    ],
)
def test_wrong_key_or_type_fails_at_compose(stub_conf, override, key):
    with pytest.raises(COMPOSE_ERRORS) as err:
        _compose([override], config_dir=stub_conf)
    assert key in str(err.value)


def test_yaml_file_with_wrong_key_or_type_fails(stub_conf, tmp_path):
    conf = tmp_path / "conf"
    shutil.copytree(stub_conf, conf)
    (conf / "agent" / "typo.yaml").write_text("name: q\nfeatures: [position]\nalpah: 0.1\n")
    (conf / "agent" / "badtype.yaml").write_text("name: q\nfeatures: [position]\nalpha: fast\n")
    (conf / "env" / "typo.yaml").write_text(
        "name: typo\nmap: static8\nmovers:\n  - {cell: [1, 1], axis: v, speed: 2}\n"
    )
    for overrides, key in (
        (["agent=typo"], "alpah"),
        (["agent=badtype"], "alpha"),
        (["env=typo"], "speed"),
    ):
        with pytest.raises(COMPOSE_ERRORS) as err:
            _compose(overrides, config_dir=conf)
        assert key in str(err.value)


def test_plus_appended_key_is_caught_by_validate(stub_conf):
    # Hydra's `+key=value` opens the config for appending, past the schema; validate() catches it.
    cfg = _compose(["+agent.alpah=0.1"], config_dir=stub_conf)
    with pytest.raises(ConfigError, match=r"^agent\.alpah: unknown key"):
        validate(cfg)
    cfg = _compose(["+bogus=1"], config_dir=stub_conf)
    with pytest.raises(ConfigError, match=r"^bogus: unknown key"):
        validate(cfg)


# ---------------------------------------------------------------------------------------------
# validate(): enumerated values
# ---------------------------------------------------------------------------------------------


TYPED_CHOICES = [
    ("agent.reward=foo", "agent.reward", hc.REWARD_SCHEMES),
    ("agent.name=sarsa", "agent.name", hc.AGENTS),
    ("agent.actions=absolute4", "agent.actions", tuple(hc.ACTION_SETS)),
    ("agent.free_space=teleport", "agent.free_space", hc.RULES),
    ("agent.danger_source=all", "agent.danger_source", hc.DANGER_SOURCES),
    ("env.mover_phase=sync", "env.mover_phase", hc.MOVER_PHASES),
    ("backend=gpu", "backend", hc.BACKENDS),
    ("agent.features=[position,colour]", "agent.features", hc.FEATURES),
    ("env.movers=[{cell:[1,1],axis:d}]", "env.movers", hc.MOVER_AXES),
    ("env.regions=[{rows:[0,1],cols:[0,1],action:jump}]", "env.regions", hc.ACTION_NAMES_ABSOLUTE),
]


@pytest.mark.parametrize("override, key, allowed", TYPED_CHOICES)
def test_typed_choices_fail_at_compose(stub_conf, override, key, allowed):
    """Enum-typed keys: OmegaConf refuses the value while composing, naming the allowed ones."""
    from hybridq.records.error_lines import hydra_error_line

    with pytest.raises(ConfigCompositionException) as err:
        _compose([override], config_dir=stub_conf)
    line = hydra_error_line(err.value)
    assert key in line and "\n" not in line
    for value in allowed:
        assert str(value) in line


def _set(node: dict, dotted: str, value) -> None:
    *parents, last = dotted.split(".")
    for part in parents:
        node = node[part]
    node[last] = value


@pytest.mark.parametrize(
    "key, value, where",
    [
        ("agent.reward", "foo", "agent.reward"),
        ("agent.name", "sarsa", "agent.name"),
        ("env.mover_phase", "sync", "env.mover_phase"),
        ("agent.features", ["position", "colour"], "agent.features[1]"),
        ("env.movers", [{"cell": [1, 1], "axis": "d", "direction": 1}], "env.movers[0].axis"),
    ],
)
def test_validate_rejects_choices_in_plain_configs(stub_conf, key, value, where):
    """A saved (plain) config is not typed: validate() checks its choices against the same
    tuples the Enums come from."""
    cfg = hc.plain_config(_compose([], config_dir=stub_conf))
    _set(cfg, key, value)
    with pytest.raises(ConfigError, match=rf"^{re.escape(where)}: .* not allowed"):
        validate(cfg)


def test_typed_choices_are_plain_strings_in_saved_configs(stub_conf):
    cfg = _compose(["agent=q", "agent.reward=area"], config_dir=stub_conf)
    assert isinstance(cfg.agent.reward, Enum) and cfg.agent.reward == "area"
    saved = hc.plain_config(cfg)
    assert type(saved["agent"]["reward"]) is str and type(saved["backend"]) is str
    assert all(type(f) is str for f in saved["agent"]["features"])


@pytest.mark.parametrize(
    "override, key, allowed",
    [
        ("env.movers=[{cell:[1,1],direction:2}]", "env.movers[0].direction", ("1", "-1")),
        ("env.start_heading=4", "env.start_heading", ("0", "1", "2", "3")),
        ("agent.danger_threshold=7", "agent.danger_threshold", ("0", "4")),
    ],
)
def test_validate_rejects_enumerated_values(stub_conf, override, key, allowed):
    cfg = _compose([override], config_dir=stub_conf)  # types are fine: compose succeeds
    with pytest.raises(ConfigError) as err:
        validate(cfg)
    msg = str(err.value)
    assert msg.startswith(f"{key}: ")
    assert "\n" not in msg
    for value in allowed:
        assert str(value) in msg


@pytest.mark.parametrize(
    "override, key",
    [
        ("agent.alpha=0", "agent.alpha"),
        ("agent.gamma=1.5", "agent.gamma"),
        ("agent.eps_start=0", "agent.eps_start"),
        ("agent.eps_end=1.5", "agent.eps_end"),
        ("agent.episodes=0", "agent.episodes"),
        ("agent.features=[]", "agent.features"),
        ("agent.features=[heading,heading]", "agent.features"),
        ("agent.progress_bins=0", "agent.progress_bins"),
        ("env.start=[1,2,3]", "env.start"),
        ("env.max_steps=0", "env.max_steps"),
        ("num_envs=0", "num_envs"),
    ],
)
def test_validate_rejects_out_of_range(stub_conf, override, key):
    cfg = _compose([override], config_dir=stub_conf)
    with pytest.raises(ConfigError, match=rf"^{key.replace('.', chr(92) + '.')}: "):
        validate(cfg)


def test_validate_regions_agent_needs_regions(stub_conf):
    cfg = _compose(["agent=regions", "env=static8"], config_dir=stub_conf)
    with pytest.raises(ConfigError, match=r"^agent\.name: 'regions' needs env\.regions"):
        validate(cfg)
    validate(_compose(["agent=regions", "env=corridor20"], config_dir=stub_conf))


def test_config_error_is_value_error():
    assert issubclass(ConfigError, ValueError)


# ---------------------------------------------------------------------------------------------
# Experiments reproduce the report's tables
# ---------------------------------------------------------------------------------------------


def _check_against_table(agent_cfg: dict, table_id: str, agent: str, where: str) -> None:
    table = REPORT_TABLES[table_id]
    for key in ("alpha", "eps_start", "eps_end", "episodes"):
        assert agent_cfg[key] == table[key], f"{where}: agent.{key} vs table {table_id}"
    assert REWARD_SCHEME_VALUES[agent_cfg["reward"]] == table["rewards"], (
        f"{where}: agent.reward={agent_cfg['reward']} vs table {table_id}"
    )
    assert agent_cfg["name"] == agent
    for key, want in REPORT_AGENT_SETTINGS[agent].items():
        assert agent_cfg[key] == want, f"{where}: agent.{key} (report setting)"


def test_experiment_files_are_the_expected_set():
    found = {p.stem for p in (CONF_DIR / "experiment").glob("report_*.yaml")}
    assert found == set(EXPERIMENTS)


@pytest.mark.parametrize("name", sorted(EXPERIMENTS))
def test_experiment_file_writes_table_values_explicitly(name):
    table_id, env, agent = EXPERIMENTS[name]
    path = CONF_DIR / "experiment" / f"{name}.yaml"
    text = path.read_text()
    assert text.splitlines()[0] == "# @package _global_"
    assert f"table {table_id}" in text.lower()
    raw = OmegaConf.load(path)
    assert list(raw.defaults) == [
        {"override /env": env},
        {"override /agent": agent},
        "_self_",
    ]
    explicit = OmegaConf.to_container(raw.agent)
    needed = {"name", "alpha", "eps_start", "eps_end", "episodes", "reward"}
    needed |= set(REPORT_AGENT_SETTINGS[agent])
    assert needed <= set(explicit), f"{name}: not written explicitly: {needed - set(explicit)}"
    _check_against_table(explicit, table_id, agent, name)


@pytest.mark.parametrize("name", sorted(EXPERIMENTS))
def test_composed_experiment_matches_report_table(name):
    table_id, env, agent = EXPERIMENTS[name]
    _require_envs(env, "dynamic35")  # dynamic35: the default env, composed before the override
    cfg = _compose([f"experiment={name}"], return_hydra_config=True)
    choices = cfg.hydra.runtime.choices
    assert (choices.env, choices.agent, choices.experiment) == (env, agent, name)
    cfg = _compose([f"experiment={name}"])
    assert cfg.env.name == env
    _check_against_table(OmegaConf.to_container(cfg.agent), table_id, agent, name)
    validate(cfg)


def test_experiment_overrides_agent_defaults_and_cli_overrides_experiment(stub_conf):
    cfg = _compose(["experiment=report_static35_hybrid"], config_dir=stub_conf)
    assert cfg.agent.free_space == "nearest_node"  # conf/agent/hybrid.yaml says rejoin
    assert cfg.agent.eps_start == 1.0
    cfg = _compose(["experiment=report_static35_q", "agent.episodes=10"], config_dir=stub_conf)
    assert cfg.agent.name == "q" and cfg.env.name == "static35" and cfg.agent.episodes == 10
    # an explicit env= on the command line still wins over the experiment's override
    cfg = _compose(["experiment=report_static8_q", "env=static35"], config_dir=stub_conf)
    assert cfg.env.name == "static35"


@pytest.mark.parametrize("name", sorted(EXPERIMENTS))
def test_experiment_composes_on_stub_conf(stub_conf, name):
    table_id, env, agent = EXPERIMENTS[name]
    cfg = _compose([f"experiment={name}"], config_dir=stub_conf)
    _check_against_table(OmegaConf.to_container(cfg.agent), table_id, agent, name)
    validate(cfg)


def test_reward_names_match_rewards_module():
    rewards = pytest.importorskip("hybridq.learning.rewards")
    if not hasattr(rewards, "reward_values"):
        pytest.skip("hybridq.learning.rewards.reward_values not available")
    h, w, occupied = 35, 35, 101
    symbols = {"-(H*W)+occupied": -(h * w) + occupied, "-(H*W)": -(h * w)}
    for scheme, values in REWARD_SCHEME_VALUES.items():
        got = rewards.reward_values(scheme, h, w, occupied)
        for column, want in values.items():
            assert got[column] == symbols.get(want, want), f"{scheme}.{column}"


def test_each_choice_is_defined_once_by_its_owner():
    # The schema and the modules that use a choice hold the owner's object, not a copy.
    from hybridq.learning import agents, choices, encoding, rewards
    from hybridq.world import batched
    from hybridq.world import choices as world_choices

    assert hc.FEATURES is choices.FEATURES is encoding.FEATURES
    assert hc.REWARD_SCHEMES is choices.REWARD_SCHEMES is rewards.REWARD_SCHEMES
    assert hc.AGENTS is choices.AGENTS is agents.AGENTS
    assert hc.ACTION_SETS is world_choices.ACTION_SETS is batched.ACTION_SETS
    assert hc.BACKENDS is world_choices.BACKENDS is batched.BACKENDS


# ---------------------------------------------------------------------------------------------
# resolved_eps_start
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "name, eps_start, has_movers, want",
    [
        ("hybrid", None, True, 0.8),
        ("hybrid", None, False, 1.0),
        ("q", None, True, 1.0),
        ("q", None, False, 1.0),
        ("regions", None, True, 1.0),
        ("hybrid", 0.5, True, 0.5),
        ("q", 0.3, False, 0.3),
        ("hybrid", 1.0, True, 1.0),
    ],
)
def test_resolved_eps_start(name, eps_start, has_movers, want):
    dc = AgentConfig(name=name, features=["heading"], eps_start=eps_start)
    assert resolved_eps_start(dc, has_movers) == want
    node = OmegaConf.structured(dc)
    got = resolved_eps_start(node, has_movers)
    assert got == want and isinstance(got, float)


def test_resolved_eps_start_on_composed_config(stub_conf):
    # eps_start null: 1.0, or 0.8 for the hybrid on a map with movers (the report's rule)
    cfg = _compose(["env=dynamic35", "agent=hybrid", "agent.eps_start=null"], config_dir=stub_conf)
    assert resolved_eps_start(cfg.agent, len(cfg.env.movers) > 0) == 0.8
    cfg = _compose(["env=static35", "agent=hybrid", "agent.eps_start=null"], config_dir=stub_conf)
    assert resolved_eps_start(cfg.agent, len(cfg.env.movers) > 0) == 1.0
    cfg = _compose(["env=dynamic35", "agent=hybrid"], config_dir=stub_conf)
    assert resolved_eps_start(cfg.agent, True) == 1.0  # the default sets it
