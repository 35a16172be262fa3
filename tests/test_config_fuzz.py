"""Property-based fuzz of the config surface (issue 38): random overrides of every schema key,
with values of the wrong type, sign, size and shape, for `train`, `evaluate` and the gym envs.

Each example ends in success or in one of the errors the commands print as one `error:` line
(exit 2), never another exception (a traceback), a hang over `TIME_LIMIT` seconds, or a silent
change of meaning (an accepted value that the config holds as another: a bool as 1, 2.5 as 2).
`train` stops where training would start (its records are the first thing written), so an
example costs a config check and a build, not a run.

A few hundred examples by default; `HYBRIDQ_FUZZ_EXAMPLES=N` runs N per test, composing each
config with Hydra itself rather than the quick composition below.

Composing with Hydra costs 0.3-0.7 s a config here. `quick_compose` composes each base (the
group overrides: `env=`, `agent=`) once with Hydra and applies the value overrides with
Hydra's own step for them (`ConfigLoaderImpl._apply_overrides_to_config`), which is what a
full compose does after loading the groups; `test_quick_compose_is_hydras` checks that.
"""

from __future__ import annotations

import copy
import json
import math
import os
import shutil
import signal
from contextlib import contextmanager
from dataclasses import fields
from pathlib import Path

import gymnasium
import numpy as np
import pytest
from hydra._internal.config_loader_impl import ConfigLoaderImpl
from hydra.core.override_parser.overrides_parser import OverridesParser
from hydra.errors import HydraException
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from omegaconf import DictConfig, ListConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

import hybridq.gym as hg
from hybridq import evaluate as evaluate_module
from hybridq.config import schema
from hybridq.config.schema import AgentConfig, Config, ConfigError, EnvConfig, compose_config
from hybridq.records import train_records
from hybridq.records.error_lines import hydra_error_line, one_line
from hybridq.records.run_folder import RUN_RECORDS
from hybridq.train import train, user_errors

EXAMPLES = int(os.environ.get("HYBRIDQ_FUZZ_EXAMPLES", "0"))
FULL_COMPOSE = EXAMPLES > 0
TIME_LIMIT = 30  # seconds an example may take

# ------------------------------------------------------------------------------------------------
# What to fuzz: every schema key, values of every kind

ENV_KEYS = [f"env.{f.name}" for f in fields(EnvConfig)]
AGENT_KEYS = [f"agent.{f.name}" for f in fields(AgentConfig)]
TOP_KEYS = [f.name for f in fields(Config) if f.name not in ("env", "agent")]
KEYS = ENV_KEYS + AGENT_KEYS + TOP_KEYS

BASES = [
    ("env=static8", "agent=q"),
    ("env=dynamic5x16", "agent=hybrid"),
    ("env=generated", "agent=hybrid", "env.num_maps=3"),
    ("env=multi", "agent=q", "env.members=[static8,dynamic5x16]"),
    ("env=corridor20", "agent=regions"),
    ("env=movingai_room32", "agent=hybrid"),
]
QUICK = ("num_envs=4", "num_threads=1", "eval_episodes=2", "progress_bar=false", "plots=false")

HUGE = [2**31, 2**63, 2**64, 10**13, 10**30, -(2**63) - 1]
VALUES = [
    # wrong sign, size, type
    *map(str, (0, -1, -7, 1, 2, 3, 7, 8, *HUGE)),
    "0.0", "-0.5", "0.5", "1.5", "2.5", "1e300", "nan", "inf", "-inf",
    "true", "false", "null", "''", "'1'", "'2.5'", "abc", "'a b'", "/nonexistent", "static8",
    "random", "fixed", "h", "v", "up", "wait", "rejoin", "unit", "q", "hybrid", "absolute6",
    # wrong shape
    "[]", "[1]", "[1,2,3]", "[-1,-1]", "[0,0]", "[5,5]", "[5,6]", "[6,5]", "[100,100]", "[1.5,2]",
    "[a,b]", "[[1,2]]", "[null]", "[true,false]", "[1000000000000,1000000000000]",
    "[0,1000000000000]", "[1,1000000000000]", "[static8]", "[maze]", "[open,open]",
    "[heading,heading]", "[position]", "[heading,sensors]", "[generated,static8]", "[multi]",
    "{a:1}", "{cell:[1,1],axis:h}",
    # movers and regions entries
    "[{cell:[1,1],axis:h}]", "[{cell:[2,5],axis:v,direction:-1,patrol:[0,4]}]",
    "[{cell:[-1,2],axis:h,patrol:[0,100]}]", "[{cell:[1,1]}]", "[{cell:[1,1],axis:h,direction:2}]",
    "[{cell:[100,100],axis:h}]", "[{cell:[1,1],axis:h,patrol:[3,1]}]",
    "[{rows:[0,1],cols:[0,1],action:up}]", "[{rows:[0,0],cols:[0,0],action:wait}]",
    "[{rows:[5,1],cols:[0,100],action:up}]", "[{rows:[0,1],cols:[0,1]}]",
]  # fmt: skip
# integers small, or far too large for any count (a large valid count is work, not a fault)
integers = st.one_of(st.integers(-10, 10), st.integers(2**40, 2**70), st.integers(-(2**70), -1))
ints = integers.map(str)
int_lists = st.lists(integers, max_size=4).map(lambda v: "[" + ",".join(map(str, v)) + "]")
values = st.one_of(st.sampled_from(VALUES), ints, int_lists)
overrides = st.lists(st.tuples(st.sampled_from(KEYS), values), min_size=1, max_size=3)


def settings_for(default: int):
    return settings(
        max_examples=EXAMPLES or default,
        deadline=None,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
        derandomize=not FULL_COMPOSE,  # the same examples in every `make test`
        database=None,
    )


# ------------------------------------------------------------------------------------------------
# Composing, quickly


_BASES: dict[tuple[str, ...], DictConfig] = {}
_PARSER = OverridesParser.create()


def _is_group(text: str) -> bool:
    return text.split("=", 1)[0] in ("env", "agent", "experiment")


def quick_compose(overrides: list[str]) -> DictConfig:
    """`compose_config(overrides)`: the groups composed once by Hydra, the value overrides
    applied by Hydra's own step for them (`_apply_overrides_to_config`)."""
    if FULL_COMPOSE:
        return compose_config(overrides)
    schema.check_bool_overrides(overrides)
    groups = tuple(o for o in overrides if _is_group(o))
    if groups not in _BASES:
        _BASES[groups] = compose_config(list(groups))
    cfg = copy.deepcopy(_BASES[groups])
    parsed = _PARSER.parse_overrides([o for o in overrides if not _is_group(o)])
    ConfigLoaderImpl._apply_overrides_to_config(parsed, cfg)
    return cfg


@pytest.mark.parametrize(
    "extra",
    [
        ["num_envs=2.5"],
        ["num_envs=true"],
        ["agent.alpha='0.5'"],
        ["env.size=[5,6,7]", "env.num_maps=2"],
        ["env.movers=[{cell:[1,1]}]"],
        ["+agent.x=1"],
        ["agent.features=[heading,heading]", "seed=-3"],
        ["env.start={a:1}"],
    ],
)
def test_quick_compose_is_hydras(extra):
    groups = ["env=generated", "agent=hybrid"]

    def outcome(fn):
        try:
            return OmegaConf.to_yaml(fn([*groups, *extra]))
        except (HydraException, OmegaConfBaseException) as exc:
            return type(exc).__name__, hydra_error_line(exc)

    assert outcome(quick_compose) == outcome(compose_config)


# ------------------------------------------------------------------------------------------------
# The checks of one example


@contextmanager
def time_limit(seconds: int = TIME_LIMIT):
    def hang(signum, frame):
        raise AssertionError(f"no answer within {seconds} s (a hang)")

    previous = signal.signal(signal.SIGALRM, hang)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


def _plain(value):
    if isinstance(value, DictConfig | ListConfig):
        return OmegaConf.to_container(value, resolve=True, enum_to_str=True)
    return getattr(value, "name", value) if hasattr(value, "value") else value


def _same_meaning(given, held) -> bool:
    """Whether the config holds the value the override gave: the same, up to a number written
    as a string ('1' for 1), an int given to a float key or 0/1 to a bool one; never a bool as
    a number, or a number rounded."""
    if isinstance(held, bool) and given in (0, 1) and not isinstance(given, float):
        return given == held  # OmegaConf's documented reading of 0 and 1 for a bool key
    if isinstance(given, bool) and isinstance(held, str):  # a name written `true`: 'True'
        return held == str(given)
    if isinstance(given, bool) or isinstance(held, bool):
        return type(given) is type(held) and given == held
    if isinstance(given, dict):
        return isinstance(held, dict) and all(
            k in held and _same_meaning(v, held[k]) for k, v in given.items()
        )
    if isinstance(given, list):
        return (
            isinstance(held, list)
            and len(given) == len(held)
            and all(_same_meaning(a, b) for a, b in zip(given, held, strict=True))
        )
    if isinstance(given, str) and not isinstance(held, str):
        try:
            given = float(given)
        except ValueError:
            return False
    if isinstance(given, int | float) and isinstance(held, int | float):
        return given == held or (math.isnan(given) and math.isnan(held))
    return str(given) == str(held)


def assert_holds_the_overrides(cfg: DictConfig, pairs: list[tuple[str, str]]) -> None:
    last = dict(pairs)  # a key given twice: the last value counts
    for key, text in last.items():
        given = _PARSER.parse_override(f"{key}={text}").value()
        held = _plain(OmegaConf.select(cfg, key))
        assert _same_meaning(given, held), f"{key}={text} held as {held!r}"


def assert_one_line_user_error(exc: BaseException) -> str:
    """`exc` is what the commands print as one `error:` line (exit 2); its line."""
    if isinstance(exc, HydraException | OmegaConfBaseException):
        line = hydra_error_line(exc)
    else:
        assert isinstance(exc, user_errors()), f"{type(exc).__name__}: {exc}"
        line = one_line(exc)
    assert line and "\n" not in line and "Traceback" not in line
    if isinstance(exc, ConfigError):  # names the key
        assert line.split(":", 1)[0].split("[", 1)[0] in KEYS or line.startswith("env."), line
    return line


class ReachedTraining(Exception):
    """Raised where `train` creates the run's records: everything before it has passed."""


@pytest.fixture(scope="module", autouse=True)
def loaded_kernels(tmp_path_factory):
    """Compile (or load from numba's cache) every kernel the fuzz reaches before any example is
    timed: in a fresh clone the first run compiles them (about a minute on 2 cores), which the
    30 s limit would take for a hang."""
    root = tmp_path_factory.mktemp("warm")
    for k, base in enumerate(BASES):
        extra = ("agent.episodes=8", "eval_every=0")
        train(quick_compose([*base, *QUICK, *extra]), root / str(k))
    for env in ("static8", "dynamic5x16"):
        made = hg.HybridQVectorEnv(env, 2)
        made.reset(seed=0)
        made.step(np.zeros(2, dtype=np.int64))


@pytest.fixture
def dry_train(monkeypatch, tmp_path):
    def records(*args, **kwargs):
        raise ReachedTraining

    monkeypatch.setattr(train_records, "TrainRecords", records)
    return tmp_path


# ------------------------------------------------------------------------------------------------
# train


@settings_for(100)
@given(base=st.sampled_from(BASES), pairs=overrides)
def test_fuzz_train_overrides(dry_train, base, pairs):
    run = dry_train / "run"
    shutil.rmtree(run, ignore_errors=True)
    texts = [*base, *QUICK, *(f"{k}={v}" for k, v in pairs)]
    with time_limit():
        try:
            cfg = quick_compose(texts)
        except (HydraException, OmegaConfBaseException, ConfigError) as exc:
            assert_one_line_user_error(exc)
            return
        try:
            train(cfg, run)
        except ReachedTraining:
            assert_holds_the_overrides(cfg, [p for p in pairs if p[0] != "num_envs"])
        except Exception as exc:  # noqa: BLE001 - what the command line would print
            assert_one_line_user_error(exc)
    assert not any((run / name).exists() for name in RUN_RECORDS)


# ------------------------------------------------------------------------------------------------
# evaluate (a run's table on other worlds, and its options)


@pytest.fixture(scope="module")
def fuzz_run(tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("fuzz") / "run"
    train(compose_config(["env=dynamic5x16", "agent=hybrid", "agent.episodes=40", *QUICK]), run)
    return run


ENV_BASES = [
    ("env=static8",),
    ("env=dynamic35",),
    ("env=generated", "env.num_maps=3"),
    ("env=multi", "env.members=[static8,dynamic5x16]"),
    ("env=movingai_room32",),
]
options = st.lists(st.tuples(st.sampled_from(["--episodes", "--seed"]), values), max_size=2).map(
    lambda pairs: [x for k, v in pairs for x in (k, v)]
)


@settings_for(30)
@given(
    base=st.sampled_from(ENV_BASES),
    pairs=st.lists(st.tuples(st.sampled_from(ENV_KEYS), values), max_size=2),
    opts=options,
)
def test_fuzz_evaluate_worlds_and_options(fuzz_run, monkeypatch, capsys, base, pairs, opts):
    monkeypatch.setattr(schema, "compose_config", quick_compose)
    for name in fuzz_run.glob("eval-*.json"):
        name.unlink()
    texts = [*base, *(f"{k}={v}" for k, v in pairs)]
    argv = [str(fuzz_run), *texts, *opts, *([] if "--episodes" in opts else ["--episodes", "2"])]
    with time_limit():
        try:
            code = evaluate_module.main(argv)
        except SystemExit as exit_:  # argparse's usage line and its error, exit 2
            assert exit_.code == 2
            assert "error:" in capsys.readouterr().err
            return
    out, err = capsys.readouterr()
    if code == 0:
        assert not err.strip() or err.startswith("note:")
        written = list(fuzz_run.glob("eval-*.json"))
        assert len(written) == 1
        env_config = json.loads(written[0].read_text())["env_config"]
        held = OmegaConf.create({"env": env_config})
        assert_holds_the_overrides(held, pairs)
    else:
        assert code == 2
        lines = [ln for ln in err.strip().splitlines() if ln.strip()]
        assert len(lines) == 1 and lines[0].startswith("error: "), err


# ------------------------------------------------------------------------------------------------
# Gymnasium envs


NUM_ENVS = [1, 2, 3, 0, -1, 2.5, True, "2", None, 2**70, 10**12, np.int64(2)]
SEEDS = [None, 0, 7, -1, 2**64 - 1, 2**64, 2**70, 1.5, "3", True, [1, 2], [], [2**70], np.int64(5)]
ACTIONS = [
    0, 4, 5, -1, 2.5, "1", True, None, 10**20, np.int64(3), np.array(2), [1], [1, 2], [1.0, 2.0],
    [True, False], np.array([1, 2], dtype=np.uint8), [10**20, 1], "ab", [[1, 2]],
]  # fmt: skip
GYM_ERRORS = (
    ValueError,
    MemoryError,
    gymnasium.error.Error,
    HydraException,
    OmegaConfBaseException,
)


@settings_for(80)
@given(
    env=st.sampled_from(["static8", "dynamic5x16", "multi", "generated", "corridor20"]),
    num_envs=st.sampled_from(NUM_ENVS),
    pairs=st.lists(st.tuples(st.sampled_from(ENV_KEYS + AGENT_KEYS), values), max_size=2),
    seed=st.sampled_from(SEEDS),
    actions=st.lists(st.sampled_from(ACTIONS), max_size=3),
    single=st.booleans(),
)
def test_fuzz_gym_envs(monkeypatch, env, num_envs, pairs, seed, actions, single):
    monkeypatch.setattr(hg, "compose_config", quick_compose)
    texts = [f"{k}={v}" for k, v in pairs]
    if env == "generated":
        texts.insert(0, "env.num_maps=3")
    with time_limit():
        try:
            if single:
                made = hg.HybridQEnv(env, overrides=texts)
                space = made.action_space
            else:
                made = hg.HybridQVectorEnv(env, num_envs, overrides=texts)
                space = made.action_space
        except GYM_ERRORS as exc:
            assert str(exc).strip() or isinstance(exc, MemoryError)
            return
        assert_holds_the_overrides(made.vector.cfg if single else made.cfg, pairs)
        try:
            made.reset(seed=seed)
        except gymnasium.error.Error as exc:
            assert "seed must be" in str(exc)
            made.reset()
        ended = False
        for action in actions:
            valid = _valid_action(action, space)
            try:
                result = made.step(action)
            except gymnasium.error.ResetNeeded:
                assert single and ended
                made.reset()
                ended = False
                continue
            except ValueError as exc:
                assert not valid, f"{action!r} refused: {exc}"
                continue
            assert valid, f"{action!r} accepted"
            if single:
                ended = result[2] or result[3]


def _valid_action(action, space) -> bool:
    """Whether `action` is an integer action (array) of `space`, by numpy's own reading."""
    if isinstance(action, bool | np.bool_ | str) or action is None:
        return False
    try:
        array = np.asarray(action)
    except (OverflowError, ValueError):
        return False
    if array.dtype.kind not in "iu":
        return False
    if isinstance(space, gymnasium.spaces.Discrete):
        return array.shape == () and 0 <= int(array) < space.n
    return array.shape == space.shape and bool(((array >= 0) & (array < space.nvec)).all())
