"""Bad input, round three (issue 38): the newer commands and the Gymnasium API.

Each case ends in one `error:` line naming the key, file or value (exit 2), or in the right
result; nothing is written into a run folder before the input is checked. In-process where the
command's `main` allows it (a subprocess only costs import time here).
"""

from __future__ import annotations

import fcntl
import os
import re
import shutil
from pathlib import Path

import gymnasium
import numpy as np
import pytest

import hybridq.gym as hg
from hybridq import animate as animate_module
from hybridq import evaluate as evaluate_module
from hybridq import plan as plan_module
from hybridq import plot as plot_module
from hybridq import soak as soak_module
from hybridq import sweep as sweep_module
from hybridq import transfer as transfer_module
from hybridq.config import build as build_module
from hybridq.config.build import RunTooLarge, build
from hybridq.config.schema import STYLE_MIN_SIZE, ConfigError, compose_config
from hybridq.maps.scenario import MapError, read_scen
from hybridq.records.run_folder import LOCK_FILE, RUN_RECORDS
from hybridq.train import prepare_argv, train
from hybridq.world import batched as batched_module
from hybridq.world import generator as generator_module
from hybridq.world.choices import STYLES
from hybridq.world.env_configs import scenario_from_env_config
from hybridq.world.generator import generate_scenarios

FAST = ("num_envs=8", "num_threads=1", "eval_episodes=4", "progress_bar=false")
TINY = ("env=static8", "agent=q", "agent.episodes=100", "log_every=20", "plots=false", *FAST)


def one_error_line(text: str) -> str:
    lines = [ln for ln in text.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, text
    assert lines[0].startswith("error: "), text
    return lines[0]


def no_records(run_dir: Path) -> bool:
    return not any((run_dir / name).exists() for name in RUN_RECORDS)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("tiny") / "run"
    train(compose_config(list(TINY)), run)
    return run


# ------------------------------------------------------------------------------------------------
# Env configs: a key the env's kind would ignore is refused, naming it


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (
            ["env=multi", "env.members=[static8]", "env.movers=[{cell:[100,100],axis:h}]"],
            r"env\.movers: not used by env=multi",
        ),
        (
            ["env=multi", "env.scen=/nonexistent", "env.scen_lines=[99]"],
            r"env\.scen: not used by env=multi",
        ),
        (
            ["env=multi", "env.members=[static8,generated]", "env.num_maps=3"],
            r"env\.num_maps: not used by env=multi",
        ),
        (["env=multi", "env.start_heading=2"], r"env\.start_heading: not used by env=multi"),
        (["env=static8", "env.num_maps=3"], r"env\.num_maps: only used by env=generated"),
        (["env=dynamic35", "env.world_seed=4"], r"env\.world_seed: only used by env=generated"),
        (["env=static8", "env.members=[static8]"], r"env\.members: only used by env=multi"),
        (["env=static8", "env.scen_lines=[3]"], r"env\.scen_lines: only used with env\.scen"),
        (
            ["env=generated", "env.movers=[{cell:[1,1],axis:h}]"],
            r"env\.movers: not used by env=generated",
        ),
        (["env=generated", "env.world_seed=-1"], r"env\.world_seed: -1 is not allowed"),
        (
            ["env=generated", "env.styles=[maze]", "env.size=[5,6]"],
            r"env\.size: maze worlds need at least 7 rows",
        ),
        (["env=generated", "env.size=[5,5]"], r"env\.size: rooms worlds need at least 6 rows"),
        (["env=multi", "env.members=[nope]"], r"env\.members\[0\]: 'nope' is no env config"),
        (["env=multi", "env.members=[static8,multi]"], r"env\.members\[1\]: env=multi cannot"),
        (
            ["env=multi", "env.members=[dynamic35,static8]", "agent=regions"],
            r"none of env=multi's members \(dynamic35, static8\) lists any",
        ),
        # found by tests/test_config_fuzz.py: counts past the int64 tensors, threads past a C int
        (["env.max_steps=9223372036854775808"], r"env\.max_steps: .* must be in \[1, 2\*\*62\]"),
        (["num_threads=2147483648"], r"num_threads: .* must be in \[1, 1024\]"),
        (["env=generated", "env.mover_count=[1,1000000000000]"], r"<= min <= max <= 256"),
    ],
)
def test_env_keys_the_env_ignores_are_refused_before_records(tmp_path, overrides, message):
    run = tmp_path / "run"
    with pytest.raises(ConfigError, match=message):
        train(compose_config([*FAST, "agent.episodes=10", *overrides]), run)
    assert no_records(run)


@pytest.mark.parametrize("value", ["-1", "2", "'7'"])
def test_numbers_for_true_false_keys_are_refused_but_0_and_1_taken(value, capsys):
    for key in ("progress_bar", "env.collision_ends_episode", "agent.learn_guided"):
        with pytest.raises(ConfigError, match=rf"^{key}: .* is not allowed; give true or false"):
            compose_config([f"{key}={value}"])
        with pytest.raises(ConfigError, match=rf"^{key}: "):
            prepare_argv([f"{key}={value}"])  # the command line, before Hydra composes
    assert soak_module.main(["--minutes", "0", f"plots={value}"]) == 2
    assert one_error_line(capsys.readouterr().err).startswith("error: plots: ")
    cfg = compose_config(["progress_bar=0", "plots=1", "agent.learn_guided=yes"])
    assert (cfg.progress_bar, cfg.plots, cfg.agent.learn_guided) == (False, True, True)


def test_evaluate_on_multi_refuses_its_ignored_keys(tmp_path):
    """`hybridq-evaluate RUN ENV_OVERRIDES`'s worlds (`on_other_worlds`) for a position-free
    table: the keys env=multi ignores are refused there too."""
    cfg = compose_config(["env=dynamic35", "agent=hybrid"])
    for overrides, message in (
        (["env=multi", "env.members=[static8,generated]", "env.num_maps=3"], "env.num_maps: not"),
        (["env=generated", "env.world_seed=-1"], "env.world_seed: -1 is not allowed"),
    ):
        with pytest.raises(ConfigError, match=message):
            evaluate_module.on_other_worlds(cfg, overrides, tmp_path)
    other = evaluate_module.on_other_worlds(cfg, ["env=multi", "env.members=[static8]"], tmp_path)
    assert list(other.env.members) == ["static8"]


def test_building_is_not_blamed_on_the_kernels(tmp_path, monkeypatch):
    """The compile notice ("loading the compiled kernels ...") covers loading the kernels only,
    not generating, planning and baking, which log their own lines."""
    from contextlib import contextmanager

    from hybridq.world import kernels

    inside, built_inside = [False], []
    real_build = build_module.build

    @contextmanager
    def notice(say, after=3.0):
        inside[0] = True
        try:
            yield
        finally:
            inside[0] = False

    def build_spy(*args, **kwargs):
        built_inside.append(inside[0])
        return real_build(*args, **kwargs)

    monkeypatch.setattr(kernels, "compile_notice", notice)
    monkeypatch.setattr(build_module, "build", build_spy)
    train(compose_config(list(TINY)), tmp_path / "run")
    assert built_inside[0] is False  # training's build (then the evaluation's)


def test_multi_member_errors_name_the_member_and_regions_read_the_members():
    with pytest.raises(MapError, match=r"^env\.members: movingai: env\.map: not set"):
        build(compose_config(["env=multi", "env.members=[movingai]"]))
    # corridor20 has regions, static8 none: the regions agent runs (region actions on one)
    parts = build(
        compose_config(["env=multi", "env.members=[corridor20,static8]", "agent=regions"])
    )
    assert [bool(s.regions) for s in parts.scenarios] == [True, False]
    assert type(parts.agent).__name__ == "RegionsAgent"


def test_world_seed_that_numpy_refuses_and_a_failing_layout_are_map_errors():
    with pytest.raises(MapError, match=r"env\.size: generated world 0 \(maze\)"):
        generate_scenarios(1, size=(5, 5), styles=("maze",))


# A (seed, world) each style fails to lay out one row and column below its minimum size
FAILS_BELOW_MINIMUM = {"rooms": (51, 2), "scatter": (194, 6), "open": (18, 3), "maze": (0, 0)}


@pytest.mark.parametrize("style", STYLES)
def test_each_style_lays_out_worlds_at_its_minimum_size(style):
    side = STYLE_MIN_SIZE[style]
    for seed in range(6):  # 60 worlds of the smallest size each
        worlds = generate_scenarios(10, size=(side, side), styles=(style,), seed=seed)
        assert len(worlds) == 10 and all(w.shape == (side, side) for w in worlds)
    if style in FAILS_BELOW_MINIMUM:  # the minimum is needed: one size below, a world fails
        seed, world = FAILS_BELOW_MINIMUM[style]
        below = {"size": (side - 1, side - 1), "styles": (style,), "seed": seed}
        with pytest.raises(MapError, match=rf"env\.size: generated world {world} \({style}\)"):
            generate_scenarios(1, worlds=[world], **below)
        generate_scenarios(1, worlds=[world], **{**below, "size": (side, side)})
    else:
        assert side == 5  # the schema's smallest


def test_generated_worlds_are_checked_against_the_memory_before_generating(tmp_path, monkeypatch):
    def no_generation(*args, **kwargs):
        raise AssertionError("generated before the memory check")

    monkeypatch.setattr(generator_module, "generate_scenarios", no_generation)
    monkeypatch.setattr("hybridq.world.env_configs.generate_scenarios", no_generation)
    monkeypatch.setattr(build_module, "available_memory_bytes", lambda: 2**30)
    run = tmp_path / "run"
    cfg = compose_config(["env=generated", "env.num_maps=100000", *FAST])
    with pytest.raises(
        RunTooLarge, match=r"100000 generated worlds of at least 8x8.*env\.num_maps"
    ):
        train(cfg, run)
    assert no_records(run)
    with pytest.raises(RunTooLarge, match=r"512 generated worlds of at least 256x256"):
        build(compose_config(["env=generated", "env.size=[256,256]"]))


def test_a_generated_world_is_drawn_from_its_own_seed(capsys):
    every = generate_scenarios(7, seed=3)
    alone = generate_scenarios(1, seed=3, worlds=[6])[0]
    assert alone.name == every[6].name and alone.movers == every[6].movers
    assert np.array_equal(alone.blocked, every[6].blocked) and alone.start == every[6].start
    assert plan_module.main(["generated", "--world", "100000"]) == 0  # one world, not 100001
    assert "<generated world 100000, seed 0>" in capsys.readouterr().out
    assert plan_module.main(["generated", "--world-seed", "-1"]) == 2
    assert "--world-seed -1: must be >= 0" in one_error_line(capsys.readouterr().err)


def test_evaluation_worlds_too_large_are_refused_before_training(tmp_path, monkeypatch):
    run = tmp_path / "run"
    with pytest.raises(RunTooLarge, match=r"10000000000000 envs.*; lower eval_episodes$"):
        train(compose_config([*TINY, "eval_episodes=10000000000000"]), run)
    assert no_records(run)
    with pytest.raises(RunTooLarge, match=r"; lower periodic_eval_episodes$"):
        train(
            compose_config([*TINY, "eval_every=50", "periodic_eval_episodes=10000000000000"]), run
        )


def test_a_map_is_planned_once_for_training_and_its_evaluations(tmp_path, monkeypatch):
    planned = []
    real = batched_module.direction_field

    def counted(scenario, *args):
        planned.append(scenario.name)
        return real(scenario, *args)

    monkeypatch.setattr(batched_module, "direction_field", counted)
    result = train(
        compose_config([*TINY, "env=dynamic5x16", "eval_every=40", "periodic_eval_episodes=3"]),
        tmp_path / "run",
    )
    assert result["eval_episodes"] == 4
    assert planned == ["dynamic5x16"]  # training, two periodic evaluations, the final one


# ------------------------------------------------------------------------------------------------
# Commands: transfer, sweep, evaluate, plot, animate


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--seeds", ""], r"--seeds '': list at least one seed"),
        (["--seeds", "x"], r"--seeds 'x': 'x' is not an integer"),
        (["--seeds", "0,1,0"], r"a seed is listed twice"),
        (["--seeds", str(2**70)], r"--seeds: 1180591620717411303424 is not allowed"),
        (["--targets", ","], r"--targets ',': name at least one env config"),
    ],
)
def test_transfer_bad_seeds_and_targets(tmp_path, capsys, args, message):
    out = tmp_path / "out"
    assert transfer_module.main([*args, "--out", str(out)]) == 2
    assert re.search(message, one_error_line(capsys.readouterr().err))
    assert not out.exists()


def test_sweep_on_a_single_run_folder_is_refused(tiny_run, tmp_path, capsys):
    run = shutil.copytree(tiny_run, tmp_path / "run")
    (run / ".hydra").mkdir(exist_ok=True)
    (run / ".hydra" / "overrides.yaml").write_text("- env=static8\n")
    assert sweep_module.main([str(run)]) == 2
    assert "a single run's folder, not a multirun's" in one_error_line(capsys.readouterr().err)
    assert not (run / "sweep.md").exists()


def test_evaluate_episodes_over_the_memory_names_the_option(tiny_run, tmp_path, capsys):
    run = shutil.copytree(tiny_run, tmp_path / "run")
    before = (run / "eval.json").read_bytes()
    assert evaluate_module.main([str(run), "--episodes", "10000000000000"]) == 2
    assert one_error_line(capsys.readouterr().err).endswith("; lower --episodes")
    assert (run / "eval.json").read_bytes() == before


@pytest.fixture
def training_elsewhere(tiny_run, tmp_path):
    """A copy of the tiny run whose lock another open file holds (as a training process)."""
    run = shutil.copytree(tiny_run, tmp_path / "run")
    fd = os.open(run / LOCK_FILE, os.O_RDWR | os.O_CREAT)
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    os.pwrite(fd, b"4242\n", 0)
    yield run
    os.close(fd)


@pytest.mark.parametrize(
    ("command", "writes"),
    [
        (lambda run: evaluate_module.main([str(run)]), "eval.json"),
        (lambda run: evaluate_module.main([str(run), "env=static35"]), "eval-NAME.json"),
        (lambda run: plot_module.main([str(run)]), "plots/"),
        (lambda run: animate_module.main([str(run), "--out", str(run / "x.gif")]), "the GIF"),
    ],
)
def test_commands_on_a_folder_still_training_are_refused(
    training_elsewhere, capsys, command, writes
):
    run = training_elsewhere
    before = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()}
    assert command(run) == 2
    line = one_error_line(capsys.readouterr().err)
    assert f"{run}: training in progress (PID 4242); {writes} would come from" in line
    assert {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()} == before
    assert not (run / "plots").exists() and not (run / "eval-static35.json").exists()


def test_commands_on_a_finished_run_take_and_release_its_lock(tiny_run, tmp_path, capsys):
    run = shutil.copytree(tiny_run, tmp_path / "run")
    assert evaluate_module.main([str(run), "--episodes", "2"]) == 0
    assert plot_module.main([str(run)]) == 0
    fd = os.open(run / LOCK_FILE, os.O_RDWR)  # released: another process could train now
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    os.close(fd)


def test_empty_scen_file_is_named_as_a_scen_file(tmp_path):
    empty = tmp_path / "x.scen"
    empty.write_text("")
    with pytest.raises(MapError, match=r"x\.scen: \.scen file is empty$"):
        read_scen(empty)
    env = {"map": "movingai/room-32-32-4", "scen": str(empty), "name": "movingai"}
    with pytest.raises(MapError, match=r"\.scen file is empty"):
        scenario_from_env_config(env)


@pytest.mark.parametrize(("name", "line"), [("curves.csv", 3), ("episodes.csv", 2)])
def test_corrupt_csv_names_file_and_line(tiny_run, tmp_path, capsys, name, line):
    """A cell that is no number, on line `line` of the file: the error names both."""
    run = shutil.copytree(tiny_run, tmp_path / "run")
    rows = (run / name).read_text().splitlines()
    header = rows[0].split(",")
    cells = rows[line - 1].split(",")
    cells[header.index("episodes" if name == "curves.csv" else "return")] = "abc"
    rows[line - 1] = ",".join(cells)
    (run / name).write_text("\n".join(rows) + "\n")
    assert plot_module.main([str(run)]) == 2
    error = one_error_line(capsys.readouterr().err)
    assert f"{run / name}:{line}: unreadable (" in error and "'abc'" in error
    assert not (run / "plots").exists()


# ------------------------------------------------------------------------------------------------
# Gymnasium: actions, seeds and sizes as Gymnasium's own envs check them


@pytest.fixture(scope="module")
def single_env():
    return hg.HybridQEnv("static8")


@pytest.mark.parametrize("action", [2.5, "1", True, np.bool_(True), 10**20, None, 5, -1, 1.0])
def test_single_env_refuses_actions_outside_its_space(single_env, action):
    single_env.reset(seed=0)
    with pytest.raises(ValueError, match=r"is not in the action space Discrete\(5\)"):
        single_env.step(action)


@pytest.mark.parametrize("action", [4, np.int64(4), np.uint8(4), np.array(4)])
def test_single_env_takes_integer_actions(single_env, action):
    single_env.reset(seed=0)
    assert single_env.step(action)[1] == -1.0  # wait: one step's reward


def test_single_env_step_after_the_end_needs_a_reset(single_env):
    single_env.reset(seed=0)
    for _ in range(3):
        *_, terminated, _truncated, info = single_env.step(0)  # forward into the wall
    assert terminated and info["outcome"] == "collision"
    with pytest.raises(gymnasium.error.ResetNeeded, match=r"call reset\(\) first"):
        single_env.step(4)
    single_env.reset()
    assert single_env.step(4)[2] is False


@pytest.mark.parametrize("seed", [2**70, -1, 1.5, "x", True, [3]])
def test_single_env_refuses_seeds_the_generator_cannot_take(single_env, seed):
    with pytest.raises(
        gymnasium.error.Error, match=r"seed must be an integer in \[0, 2\*\*64 - 1\]"
    ):
        single_env.reset(seed=seed)


def test_vector_env_checks_actions_seeds_and_size():
    envs = hg.HybridQVectorEnv("static8", 2)
    with pytest.raises(gymnasium.error.ResetNeeded):
        envs.step([4, 4])
    envs.reset(seed=[7, 8])
    for bad in ([1.0, 2.0], [1, 2, 3], [True, False], [10**20, 1], [None, 1], [1, 5], "ab", 4):
        with pytest.raises(ValueError, match=r"actions must be integers in 0\.\.4 of shape \(2,\)"):
            envs.step(bad)
    assert list(envs.step(np.array([4, 4], dtype=np.int32))[1]) == [-1.0, -1.0]
    for seed in ([2**70], [], "ab", [1.5], 2**64):
        with pytest.raises(gymnasium.error.Error, match=r"seed must be"):
            envs.reset(seed=seed)
    for n in (2.5, 0, True, "2"):
        with pytest.raises(ValueError, match=r"num_envs must be an integer >= 1"):
            hg.HybridQVectorEnv("static8", n)
    with pytest.raises(ValueError, match=r"num_envs must be an integer >= 1, not 2\.5"):
        gymnasium.make_vec(
            "hybridq/Static8-v0", num_envs=2.5, vectorization_mode="vector_entry_point"
        )
    with pytest.raises(RunTooLarge, match=r"1000000000000 envs .*; lower num_envs$"):
        gymnasium.make_vec(
            "hybridq/Static8-v0", num_envs=10**12, vectorization_mode="vector_entry_point"
        )
    with pytest.raises(ValueError, match=r"overrides must be a list"):
        hg.HybridQVectorEnv("static8", 1, overrides="agent.reward=unit")
