"""Reliability guards: run-folder lock, memory budget, unwritable folders, paths, seeds, warnings.

1. A run locks its folder: a second run (fresh or resume) on it is refused at once, naming the
   holder's PID, and the first finishes untouched (real processes).
2. Memory: the world (maps, envs) and Q-table are estimated before allocation and refused over
   the available memory; num_envs above agent.episodes is clamped with a warning; a large setup
   says so before it starts.
3. A run folder that cannot be written (a file in the way, /dev/null, /proc, read-only, full
   disk) is one `error:` line and exit 2; the last checkpoint stays good and the hint resumes.
4. resume= and evaluate take a run folder or its q_table.pt and refuse other files; a resume
   logs into the run's own train.log and makes no new outputs/ folder.
5. Seeds outside what torch takes are refused with the range.
6. Keys and doubtful input: objective, eval.json labels, plan --png, edited .hydra/config.yaml,
   missing episodes.csv, Moving AI type, movers over the goal or duplicated, rising epsilon.
7. A multirun keeps going past a failing job; the sweep report names its error.
8. SIGTERM during startup or evaluation: one line, exit 143.
"""

from __future__ import annotations

import errno
import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

import hybridq.config.build as components_module
import hybridq.records.checkpoints as checkpoints_module
import hybridq.train as train_module
from hybridq import evaluate as evaluate_module
from hybridq import plan as plan_module
from hybridq.config.schema import (
    TORCH_SEED_RANGE,
    TRAIN_SEED_RANGE,
    ConfigError,
    compose_config,
    validate,
)
from hybridq.maps.scenario import make_scenario, parse_movingai_map
from hybridq.records.run_files import load_checkpoint
from hybridq.records.run_folder import (
    CHECKPOINT,
    CheckpointError,
    RunFolderBusy,
    RunFolderUnwritable,
    lock_run_folder,
    unlock_run_folder,
)
from hybridq.sweep import load_sweep
from hybridq.train import train
from tests.test_reliability import python

REPO = Path(__file__).resolve().parents[1]
FAST = ("num_envs=8", "num_threads=1", "eval_episodes=4", "progress_bar=false", "plots=false")
TINY = ("env=static8", "agent=q", "agent.episodes=200", *FAST)


def cfg_of(*overrides: str):
    return compose_config(list(overrides))


def one_error_line(text: str) -> str:
    """The single `error:` line of a CLI's stderr (fails on anything else, e.g. a traceback)."""
    lines = [ln for ln in text.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, text
    assert lines[0].startswith("error: "), text
    return lines[0]


def patched_cli(patch: str, *args: str, cwd: Path) -> subprocess.Popen:
    """`python -m hybridq.train ARGS` with `patch` (Python code) run first in the process."""
    code = textwrap.dedent(patch) + "\nimport sys\nimport hybridq.train as t\n"
    code += f"sys.argv = ['hybridq.train', *{list(args)!r}]\nt.cli()\n"
    return python("-c", code, cwd=cwd)


def wait_for(path: Path, proc: subprocess.Popen, timeout: float = 120.0) -> None:
    deadline = time.monotonic() + timeout
    while not path.exists():
        if proc.poll() is not None:
            raise AssertionError(f"process ended early: {proc.communicate()}")
        assert time.monotonic() < deadline, f"{path} did not appear in time"
        time.sleep(0.02)


# The tick (or build, or evaluation) of a patched CLI process touches STARTED and waits for GO:
# the test acts while the process is at a known point, without timing guesses.
HOLD = """
import os, time
from pathlib import Path
import hybridq.evaluate as ev
import hybridq.learning.loop as loop
import hybridq.train as t

def hold(real):
    def held(*args, **kwargs):
        Path(os.environ["HQ_STARTED"]).touch()
        while not Path(os.environ["HQ_GO"]).exists():
            time.sleep(0.02)
        return real(*args, **kwargs)
    return held
"""


def held_cli(where: str, tmp_path: Path, *args: str) -> tuple[subprocess.Popen, Path, Path]:
    started, go = tmp_path / f"started-{where}", tmp_path / f"go-{where}"
    os.environ["HQ_STARTED"], os.environ["HQ_GO"] = str(started), str(go)
    try:
        proc = patched_cli(HOLD + f"\n{where} = hold({where})\n", *args, cwd=tmp_path)
    finally:
        del os.environ["HQ_STARTED"], os.environ["HQ_GO"]
    return proc, started, go


# ------------------------------------------------------------------------------------------------
# 1. The run-folder lock


@pytest.mark.slow
def test_second_run_on_a_busy_folder_is_refused_and_the_first_finishes_untouched(tmp_path):
    run = tmp_path / "run"
    first, started, go = held_cli(
        "loop.TrainLoop.tick_into", tmp_path, *TINY, "seed=1", f"hydra.run.dir={run}"
    )
    wait_for(started, first)  # training: the folder is locked, .hydra/ written
    hydra_config = (run / ".hydra" / "config.yaml").read_bytes()
    second = python("-m", "hybridq.train", *TINY, "seed=2", f"hydra.run.dir={run}", cwd=tmp_path)
    resume = python("-m", "hybridq.train", f"resume={run}", cwd=tmp_path)
    for proc in (second, resume):
        out, err = proc.communicate(timeout=120)
        assert proc.returncode == 2, err
        line = one_error_line(err)
        assert f"run folder in use by another run (PID {first.pid})" in line, line
    assert (run / ".hydra" / "config.yaml").read_bytes() == hydra_config  # not rewritten
    go.touch()
    out, err = first.communicate(timeout=120)
    assert first.returncode == 0, err
    assert json.loads((run / "eval.json").read_text())["seed"] == 1
    assert load_checkpoint(run)["config"]["seed"] == 1
    assert "error" not in (run / "train.log").read_text().lower()
    assert not (tmp_path / "outputs").exists()  # the refused resume made no folder either


def test_lock_is_reentrant_and_released_after_a_run(tmp_path):
    run = tmp_path / "run"
    train(cfg_of(*TINY), run)
    train(cfg_of(*TINY, "seed=4"), run)  # the first run released its lock
    lock_run_folder(run)
    lock_run_folder(run)  # the same process may take it again (the CLI locks before train)
    unlock_run_folder(run)
    holder = python(
        "-c",
        f"from hybridq.records.run_files import lock_run_folder as l; l({str(run)!r}); print('ok')",
        cwd=tmp_path,
    )
    assert holder.communicate(timeout=60)[0].strip() == "ok"  # free again for others


def test_lock_held_by_another_process_is_refused_in_process(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    holder = python(
        "-c",
        "import time\nfrom hybridq.records.run_files import lock_run_folder as l\n"
        f"l({str(run)!r}); print('locked', flush=True); time.sleep(600)",
        cwd=tmp_path,
    )
    assert holder.stdout.readline().strip() == "locked"
    try:
        with pytest.raises(RunFolderBusy, match=rf"in use by another run \(PID {holder.pid}\)"):
            train(cfg_of(*TINY), run)
        assert not (run / "episodes.csv").exists()
    finally:
        holder.kill()
        holder.communicate()


# ------------------------------------------------------------------------------------------------
# 2. Memory and size


def test_world_over_the_memory_budget_is_refused_before_building(monkeypatch, tmp_path):
    monkeypatch.setattr(components_module, "available_memory_bytes", lambda: 64 * 2**20)

    def no_world(*args, **kwargs):
        raise AssertionError("World built despite the estimate")

    monkeypatch.setattr(components_module, "World", no_world)
    with pytest.raises(components_module.RunTooLarge, match=r"1000000 envs .*lower num_envs"):
        train(cfg_of("env=dynamic35", "num_envs=1000000", "agent.episodes=2000000"), tmp_path)
    big = tmp_path / "open.map"
    rows = ["." * 300 for _ in range(300)]
    rows[0], rows[-1] = "S" + rows[0][1:], rows[-1][:-1] + "G"
    big.write_text("\n".join(rows) + "\n")
    with pytest.raises(components_module.RunTooLarge, match=r"up to 300x300 .*smaller map"):
        train(cfg_of("env=static8", f"env.map={big}", *FAST), tmp_path / "big")
    assert not (tmp_path / "big").exists()


def test_q_table_counts_in_the_memory_budget(monkeypatch, tmp_path):
    maps, envs = components_module.world_bytes(
        components_module.scenario_from_env_config(cfg_of("env=static8").env), 8
    )
    monkeypatch.setattr(components_module, "available_memory_bytes", lambda: maps + envs + 1024)
    with pytest.raises(components_module.RunTooLarge, match=r"Q-table .*state features"):
        train(cfg_of("env=static8", "agent=q", *FAST), tmp_path / "run")


def test_num_envs_above_episodes_is_clamped_with_a_warning(tmp_path, caplog):
    run = tmp_path / "run"
    with caplog.at_level(logging.WARNING, logger="hybridq.train"):
        result = train(cfg_of("env=static8", "agent=q", "agent.episodes=5", "num_envs=64",
                              *FAST[1:]), run)  # fmt: skip
    assert "num_envs=64 is more than agent.episodes=5 needs; using num_envs=5" in caplog.text
    ckpt = load_checkpoint(run)
    assert ckpt["config"]["num_envs"] == 5 and ckpt["world_state"]["cell"].shape == (5,)
    assert result["episodes"] == 5
    assert len((run / "episodes.csv").read_text().splitlines()) == 1 + 5


def test_large_setup_reports_progress(monkeypatch, caplog):
    monkeypatch.setattr(components_module, "LARGE_SETUP_CELLS", 10)
    with caplog.at_level(logging.INFO, logger="hybridq.config.build"):
        components_module.build(cfg_of("env=static8", "agent=q", "num_envs=2"))
    assert "planning and baking 1 scenario(s)" in caplog.text
    assert "planned and baked in" in caplog.text
    caplog.clear()
    monkeypatch.setattr(components_module, "LARGE_SETUP_CELLS", 10**9)
    with caplog.at_level(logging.INFO, logger="hybridq.config.build"):
        components_module.build(cfg_of("env=static8", "agent=q", "num_envs=2"))
    assert "planning" not in caplog.text  # small maps stay quiet


# ------------------------------------------------------------------------------------------------
# 3. Run folders that cannot be written


def _failing_checkpoint_writes(monkeypatch, fail_from: int, err: int = errno.ENOSPC) -> list[int]:
    """Checkpoint writes from the `fail_from`-th on raise `err`; returns the list of the
    `episodes_done` of the checkpoints written whole."""
    real, calls, written = checkpoints_module.save_checkpoint, [], []

    def save(path, payload):
        calls.append(path)
        if len(calls) >= fail_from:
            raise OSError(err, os.strerror(err))
        real(path, payload)
        written.append(load_checkpoint(path)["episodes_done"])

    monkeypatch.setattr(checkpoints_module, "save_checkpoint", save)
    return written


@pytest.mark.parametrize("err", [errno.ENOSPC, errno.EROFS, errno.EACCES])
def test_write_failure_mid_run_keeps_the_last_checkpoint_and_resumes_exactly(
    tmp_path, monkeypatch, err
):
    config = (
        *TINY,
        "agent.episodes=400",
        "checkpoint_every=100",
        "checkpoint_min_seconds=0",
        "log_every=50",
    )
    ref = tmp_path / "ref"
    train(cfg_of(*config), ref)
    run = tmp_path / "run"
    written = _failing_checkpoint_writes(monkeypatch, fail_from=2, err=err)
    with pytest.raises(RunFolderUnwritable, match=os.strerror(err)) as stop:
        train(cfg_of(*config), run)
    assert str(stop.value).startswith(f"cannot write the run folder {run}")
    assert len(written) == 1 and 100 <= written[0] < 400  # a periodic one, not the final
    assert load_checkpoint(run)["episodes_done"] == written[0]  # kept whole
    monkeypatch.undo()
    train(cfg_of(*config, f"resume={run}"), run)
    assert torch.equal(load_checkpoint(run)["q_table"], load_checkpoint(ref)["q_table"])
    assert (run / "episodes.csv").read_text() == (ref / "episodes.csv").read_text()
    # the raw TensorBoard files: one point per tag and step, as the uninterrupted run's
    points, ref_points = _raw_scalar_steps(run / "tb"), _raw_scalar_steps(ref / "tb")
    assert len(points) == len(set(points)) and sorted(points) == sorted(ref_points)


def _raw_scalar_steps(log_dir: Path) -> list[tuple[str, int]]:
    """(tag, step) of every scalar in the event files, read record by record (no purging)."""
    from tensorboard.backend.event_processing.event_file_loader import EventFileLoader

    return [
        (value.tag, event.step)
        for path in sorted(log_dir.glob("events.out.tfevents.*"))
        for event in EventFileLoader(str(path)).Load()
        for value in event.summary.value
        if value.tag.startswith(("train/", "perf/"))
    ]


@pytest.mark.slow
def test_cli_unwritable_run_folders_are_one_line_exit_2(tmp_path):
    cases = {
        "dev-null": "/dev/null",  # refused when the CLI takes the folder's lock
        "proc": "/proc/hybridq-test/${now:%H}",  # an interpolation: Hydra's own mkdir fails
    }
    procs = {
        name: python("-m", "hybridq.train", *TINY, f"hydra.run.dir={d}", cwd=tmp_path)
        for name, d in cases.items()
    }
    # a full disk mid-run (fault-injected at the second checkpoint), in a folder with a space
    full = tmp_path / "full disk"
    patch = """
    import errno
    import hybridq.records.checkpoints as c
    real, calls = c.save_checkpoint, []
    def save(path, payload):
        calls.append(path)
        if len(calls) >= 2:
            raise OSError(errno.ENOSPC, "No space left on device")
        real(path, payload)
    c.save_checkpoint = save
    """
    procs["full"] = patched_cli(
        patch, *TINY, "agent.episodes=400", "checkpoint_every=100", "checkpoint_min_seconds=0",
        f"hydra.run.dir={full}",
        cwd=tmp_path,
    )  # fmt: skip
    lines = {}
    for name, proc in procs.items():
        out, err = proc.communicate(timeout=300)
        assert proc.returncode == 2, (name, err)
        lines[name] = one_error_line(err)
        assert "cannot write the run folder" in lines[name], (name, lines[name])
    full_line = lines["full"]
    assert "No space left on device" in full_line
    assert f"python -m hybridq.train 'resume={full}'" in full_line  # shell-quoted
    assert load_checkpoint(full)["episodes_done"] >= 100


def test_run_folders_that_cannot_be_created_are_refused_before_hydra(tmp_path):
    a_file = tmp_path / "a-file"
    a_file.write_text("x")
    for folder, reason in (
        (a_file, "File exists (a file is in the way of the run folder)"),
        (a_file / "run", "Not a directory (a file is in the way of the run folder)"),
        (Path("/proc/hybridq-test"), "No such file or directory"),
    ):
        with pytest.raises(RunFolderUnwritable, match="cannot write the run folder ") as err:
            train_module.prepare_argv([*TINY, f"hydra.run.dir={folder}"])
        assert str(err.value).endswith(reason)
    assert a_file.read_text() == "x"


def _unshare_works() -> bool:
    if not shutil.which("unshare") or os.geteuid() != 0:
        return False
    return subprocess.run(["unshare", "-m", "true"], capture_output=True).returncode == 0


@pytest.mark.slow
@pytest.mark.skipif(not _unshare_works(), reason="needs root and mount namespaces (unshare -m)")
def test_read_only_and_full_file_systems(tmp_path):
    """Real file systems in a private mount namespace: a read-only tmpfs, and a 256 KiB tmpfs
    that fills up mid-run (root ignores permissions, so chmod cannot make a folder read-only)."""
    ro, small = tmp_path / "ro", tmp_path / "small"
    ro.mkdir()
    small.mkdir()
    train_args = " ".join(f"'{a}'" for a in TINY)
    script = f"""
    mount -t tmpfs -o size=64k,ro tmpfs {ro}
    mount -t tmpfs -o size=256k tmpfs {small}
    {sys.executable} -m hybridq.train {train_args} hydra.run.dir={ro}/run 2> {tmp_path}/ro.err
    echo $? > {tmp_path}/ro.rc
    {sys.executable} -m hybridq.train {train_args} agent.episodes=30000 checkpoint_every=500 \\
        checkpoint_min_seconds=0 hydra.run.dir={small}/run 2> {tmp_path}/full.err
    echo $? > {tmp_path}/full.rc
    cp -r {small}/run {tmp_path}/full-run
    """
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    subprocess.run(["unshare", "-m", "sh", "-c", textwrap.dedent(script)], env=env, timeout=600)
    assert (tmp_path / "ro.rc").read_text().strip() == "2"
    assert "Read-only file system" in one_error_line((tmp_path / "ro.err").read_text())
    assert (tmp_path / "full.rc").read_text().strip() == "2"
    line = one_error_line((tmp_path / "full.err").read_text())
    assert "No space left on device" in line and "resume=" in line
    assert load_checkpoint(tmp_path / "full-run")["episodes_done"] >= 500


# ------------------------------------------------------------------------------------------------
# 4. resume= and evaluate paths


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("tiny") / "run"
    train(cfg_of(*TINY), run)
    return run


def copy_run(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def test_resume_and_evaluate_take_the_checkpoint_file_and_refuse_others(tmp_path, tiny_run, capsys):
    run = copy_run(tiny_run, tmp_path / "run")
    train(cfg_of(*TINY, f"resume={run / CHECKPOINT}"), run)  # the checkpoint's path: its run
    with pytest.raises(CheckpointError, match=r"eval.json: not a run folder or its q_table.pt"):
        train(cfg_of(*TINY, f"resume={run / 'eval.json'}"), run)
    assert evaluate_module.main([str(run / "eval.json")]) == 2
    assert "expected a folder holding q_table.pt" in one_error_line(capsys.readouterr().err)
    assert evaluate_module.main([str(run / CHECKPOINT), "--episodes", "3"]) == 0
    assert json.loads((run / "eval.json").read_text())["eval_episodes"] == 3


@pytest.mark.slow
def test_cli_resume_logs_into_the_run_and_warns_about_edits(tmp_path):
    run = tmp_path / "my run"
    first = python("-m", "hybridq.train", *TINY, f"hydra.run.dir={run}", cwd=tmp_path)
    assert first.communicate(timeout=300)[0] and first.returncode == 0
    config_yaml = run / ".hydra" / "config.yaml"
    edited = config_yaml.read_text().replace("seed: 0", "seed: 9")
    config_yaml.write_text(edited)
    (run / "episodes.csv").unlink()
    resume = python("-m", "hybridq.train", f"resume={run / CHECKPOINT}", cwd=tmp_path)
    out, err = resume.communicate(timeout=300)
    assert resume.returncode == 0, err
    assert f"records in {run}" in out
    log = (run / "train.log").read_text()
    assert log.count("q on static8") == 2 and "resumed from" in log  # the run's own log
    assert "edits to that file are ignored" in log and "seed: 0 in the checkpoint" in log
    assert "episodes.csv is missing" in log
    assert config_yaml.read_text() == edited  # .hydra/ is the run's record: not rewritten
    assert not (tmp_path / "outputs").exists()


@pytest.mark.parametrize("folder", ["outputs/2026-12-16/10-00-00-123456", "a b", "it's, [odd] $x"])
def test_resume_hint_pastes_back_to_the_same_folder(folder):
    import shlex

    from hydra.core.override_parser.overrides_parser import OverridesParser

    hint = train_module.resume_hint(Path(folder))
    words = shlex.split(hint)  # what the shell passes on
    assert words[:3] == ["python", "-m", "hybridq.train"] and len(words) == 4
    override = OverridesParser.create().parse_override(words[3])  # what Hydra makes of it
    assert override.key_or_group == "resume" and override.value() == folder
    if folder.startswith("outputs"):
        assert hint == f"python -m hybridq.train resume={folder}"  # plain paths stay plain


# ------------------------------------------------------------------------------------------------
# 5. Seeds


def test_seeds_outside_the_generators_range_are_refused(tmp_path, tiny_run, capsys):
    low, high = TRAIN_SEED_RANGE
    for seed in (high + 1, low - 1, 2**64):
        with pytest.raises(ConfigError, match=rf"seed: {seed} is not allowed; must be in \["):
            validate(cfg_of(*TINY, f"seed={seed}"))
    validate(cfg_of(*TINY, f"seed={high}"))
    validate(cfg_of(*TINY, f"seed={low}"))
    run = copy_run(tiny_run, tmp_path / "run")
    with pytest.raises(SystemExit) as stop:
        evaluate_module.main([str(run), "--seed", str(TORCH_SEED_RANGE[1] + 1)])
    assert stop.value.code == 2
    assert "must be in [" in capsys.readouterr().err
    assert (
        evaluate_module.main([str(run), "--seed", str(TORCH_SEED_RANGE[1]), "--episodes", "2"]) == 0
    )


# ------------------------------------------------------------------------------------------------
# 6. Every key used or refused; doubtful input warned about


def test_unknown_objective_is_refused_with_the_allowed_names():
    with pytest.raises(ConfigError, match=r"objective: 'foo' is not allowed; choose one of: "
                                          r"success_rate, collision_rate"):  # fmt: skip
        validate(cfg_of("objective=foo"))
    validate(cfg_of("objective=mean_return"))


def test_evaluate_labels_eval_json_with_the_checkpoints_run(tmp_path, tiny_run):
    other = tmp_path / "other"
    train(cfg_of("env=static8", "agent=hybrid", "agent.episodes=100", *FAST, "seed=3"), other)
    shutil.copy(tiny_run / CHECKPOINT, other / CHECKPOINT)  # tiny_run: q, seed 0
    assert evaluate_module.main([str(other), "--episodes", "2"]) == 0
    result = json.loads((other / "eval.json").read_text())
    assert (result["agent"], result["env"], result["seed"]) == ("q", "static8", 0)
    assert "train_seconds" not in result  # the old file's training fields were of another run


def test_plan_png_writes_and_prints_the_exact_path(tmp_path, capsys):
    bare = tmp_path / "x"
    assert plan_module.main(["static8", "--png", str(bare)]) == 0
    out = capsys.readouterr().out
    assert (tmp_path / "x.png").is_file() and not bare.exists()
    assert f"wrote {tmp_path / 'x.png'} (.png added" in out
    named = tmp_path / "y.png"
    assert plan_module.main(["static8", "--png", str(named)]) == 0
    assert f"wrote {named}\n" in capsys.readouterr().out and named.is_file()


def test_edited_hydra_config_and_missing_records_warn_on_resume(tmp_path, tiny_run, caplog):
    run = copy_run(tiny_run, tmp_path / "run")
    saved = load_checkpoint(run)["config"]
    (run / ".hydra").mkdir()
    OmegaConf.save(OmegaConf.create({**saved, "seed": 5}), run / ".hydra" / "config.yaml")
    (run / "episodes.csv").unlink()
    (run / "curves.csv").unlink()
    with caplog.at_level(logging.WARNING):
        train(cfg_of(*TINY, f"resume={run}"), run)
    text = caplog.text
    assert "config.yaml differs from the checkpoint's config (seed: 0 in the checkpoint, 5 in " \
        "the file)" in text  # fmt: skip
    assert "episodes.csv is missing, but the checkpoint is at episode 200" in text
    assert "curves.csv is missing" in text
    caplog.clear()
    OmegaConf.save(OmegaConf.create(saved), run / ".hydra" / "config.yaml")
    with caplog.at_level(logging.WARNING):
        train(cfg_of(*TINY, f"resume={run}"), run)
    assert "differs" not in caplog.text and "missing" not in caplog.text


def test_doubtful_maps_and_movers_warn_once_each(caplog):
    with caplog.at_level(logging.WARNING, logger="hybridq.maps.scenario"):
        parse_movingai_map("type foo\nheight 1\nwidth 2\nmap\n..\n", "x.map")
        parse_movingai_map("type octile\nheight 1\nwidth 2\nmap\n..\n", "y.map")
    assert [r.getMessage() for r in caplog.records] == [
        "x.map: Moving AI map type 'foo': only 'octile' is known; read as an octile grid"
    ]
    caplog.clear()
    blocked = np.zeros((3, 5), dtype=bool)
    mover = {"cell": [1, 2], "axis": "h"}
    with caplog.at_level(logging.WARNING, logger="hybridq.maps.scenario"):
        make_scenario(blocked, (0, 0), (2, 4), movers=[mover, dict(mover)], source="m.map")
        make_scenario(blocked, (0, 0), (1, 4), movers=[mover], source="g.map")
    assert [r.getMessage() for r in caplog.records] == [
        "m.map: mover 1 is a duplicate of mover 0",
        "g.map: mover 0 patrol covers the goal (1, 4): the goal is blocked while it is there",
    ]


def test_rising_epsilon_warns(tmp_path, caplog):
    with caplog.at_level(logging.WARNING, logger="hybridq.train"):
        train(cfg_of(*TINY, "agent.eps_start=0.1", "agent.eps_end=0.5"), tmp_path / "run")
    assert "agent.eps_end=0.5 is above agent.eps_start=0.1" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="hybridq.train"):
        train(cfg_of(*TINY), tmp_path / "run2")
    assert "eps_end" not in caplog.text


# ------------------------------------------------------------------------------------------------
# 7. Multirun


@pytest.mark.slow
def test_multirun_keeps_going_past_a_failing_job_and_the_report_names_it(tmp_path):
    sweep = tmp_path / "sweep"
    proc = python(
        "-m", "hybridq.train", "-m", *TINY, "agent.alpha=0.1,5,0.2", f"hydra.sweep.dir={sweep}",
        cwd=tmp_path,
    )  # fmt: skip
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 2, err
    assert "Traceback" not in err
    assert "error: agent.alpha: 5.0 is not allowed" in err
    assert (sweep / "0" / "eval.json").is_file() and (sweep / "2" / "eval.json").is_file()
    report = load_sweep(sweep)
    assert [j.num for j in report.failed] == [1]
    assert (
        report.failed[0].problem == "failed: agent.alpha: 5.0 is not allowed; must be in (0.0, 1.0]"
    )


# ------------------------------------------------------------------------------------------------
# 8. SIGTERM outside the training loop


@pytest.mark.slow
def test_sigterm_during_startup_and_evaluation_is_one_line_exit_143(tmp_path):
    run = tmp_path / "a run"
    startup, started, _ = held_cli("t._build", tmp_path, *TINY, f"hydra.run.dir={tmp_path / 's'}")
    evaluating, eval_started, _ = held_cli("ev.evaluate", tmp_path, *TINY, f"hydra.run.dir={run}")
    wait_for(started, startup)
    startup.send_signal(signal.SIGTERM)
    wait_for(eval_started, evaluating)
    evaluating.send_signal(signal.SIGTERM)
    out, err = startup.communicate(timeout=120)
    assert startup.returncode == 128 + signal.SIGTERM, err
    assert (
        err.strip() == "interrupted (SIGTERM); no checkpoint was written yet; start the run again"
    )
    out, err = evaluating.communicate(timeout=120)
    assert evaluating.returncode == 128 + signal.SIGTERM, err
    assert (
        err.strip() == f"interrupted (SIGTERM); resume with: python -m hybridq.train 'resume={run}'"
    )
    assert not (run / "eval.json").exists() and load_checkpoint(run)["episodes_done"] == 200


def test_sigterm_during_evaluate_cli_leaves_eval_json(tmp_path, tiny_run, monkeypatch, capsys):
    run = copy_run(tiny_run, tmp_path / "run")
    before = (run / "eval.json").read_bytes()

    def terminated(*args, **kwargs):
        os.kill(os.getpid(), signal.SIGTERM)  # the handler main() installed raises here
        raise AssertionError("SIGTERM did not interrupt")

    monkeypatch.setattr(evaluate_module, "evaluate", terminated)
    assert evaluate_module.main([str(run)]) == 128 + signal.SIGTERM
    assert capsys.readouterr().err == "interrupted (SIGTERM); eval.json was not rewritten\n"
    assert (run / "eval.json").read_bytes() == before
    assert signal.getsignal(signal.SIGTERM) == signal.SIG_DFL  # restored


def test_evaluate_into_an_unwritable_run_folder_is_one_line(
    tmp_path, tiny_run, monkeypatch, capsys
):
    run = copy_run(tiny_run, tmp_path / "run")
    before = (run / "eval.json").read_bytes()

    def read_only(path, obj):
        raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(path))

    monkeypatch.setattr(evaluate_module, "write_json", read_only)
    assert evaluate_module.main([str(run), "--episodes", "2"]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert (
        line
        == f"error: cannot write the run folder {run}: {run / 'eval.json'}: Read-only file system"
    )
    assert (run / "eval.json").read_bytes() == before


def test_cli_freezes_the_imports_out_of_the_cyclic_collector(tmp_path):
    """From the command line the training machinery's imports (torch's objects) are frozen out
    of the cyclic collector, whose full passes over them cost a default run ~0.5 s here (three
    during `import torch`, one at the kernels' loading, one at exit): the run makes at most two
    full passes before it exits (one before the training loop)."""
    patch = """
    import atexit, gc, sys
    full = []
    gc.callbacks.append(lambda phase, info: phase == "start" and info["generation"] == 2
                        and full.append(1))
    atexit.register(lambda: print(f"GC {gc.get_freeze_count()} {len(full)}", file=sys.stderr))
    """
    proc = patched_cli(patch, *TINY, f"hydra.run.dir={tmp_path / 'run'}", cwd=tmp_path)
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    frozen, passes = (int(x) for x in err.split("GC ")[-1].split()[:2])
    assert frozen > 100_000, err  # torch alone is several hundred thousand objects
    assert passes <= 2, err
