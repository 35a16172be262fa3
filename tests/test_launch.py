"""The command line under Hydra: relative paths resolved against the launch folder whatever
`hydra.job.chdir` says, and `--help` offering only real group choices."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

from hybridq.records.run_files import load_checkpoint

REPO = Path(__file__).resolve().parents[1]
SMALL = [
    "agent=q",
    "agent.episodes=64",
    "num_envs=16",
    "checkpoint_every=32",
    "checkpoint_min_seconds=0",
    "eval_episodes=4",
    "backend=torch",
    "progress_bar=false",
    "plots=false",
]


def _train(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    env.pop("HYDRA_FULL_ERROR", None)
    return subprocess.run(
        [sys.executable, "-m", "hybridq.train", *args],
        cwd=cwd, env=env, capture_output=True, text=True, timeout=300,
    )  # fmt: skip


def test_relative_map_and_resume_paths_under_job_chdir(tmp_path):
    (tmp_path / "maps").mkdir()
    shutil.copy(REPO / "hybridq" / "maps" / "static8.map", tmp_path / "maps" / "mine.map")
    chdir = ["hydra.job.chdir=true"]
    first = _train(["env=static8", "env.map=maps/mine.map", "hydra.run.dir=run1", *chdir, *SMALL],
                   tmp_path)  # fmt: skip
    assert first.returncode == 0, first.stderr
    saved = load_checkpoint(tmp_path / "run1")["config"]
    assert Path(saved["env"]["map"]) == tmp_path / "maps" / "mine.map"

    # a finished run: resuming it re-evaluates; Hydra runs the task inside run2
    (tmp_path / "run1" / "eval.json").unlink()
    again = _train(["resume=run1", "hydra.run.dir=run2", *chdir], tmp_path)
    assert again.returncode == 0, again.stderr
    assert (tmp_path / "run1" / "eval.json").is_file()


def test_shipped_map_name_stays_a_name(tmp_path):
    """A bare name is a shipped map unless a file of that name is in the launch folder (a folder
    named like it, e.g. a run folder, is not a map)."""
    (tmp_path / "static8").mkdir()
    done = _train(["env=static8", "hydra.run.dir=static8", "hydra.job.chdir=true", *SMALL],
                  tmp_path)  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert load_checkpoint(tmp_path / "static8")["config"]["env"]["map"] == "static8"


def test_help_offers_no_schema_as_a_choice(tmp_path):
    done = _train(["--help"], tmp_path)
    assert done.returncode == 0, done.stderr
    assert "static8" in done.stdout and "hybrid" in done.stdout
    assert "_schema" not in done.stdout
    assert "device" not in done.stdout


def _plain_hydra(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    """The same command through `main()` alone: Hydra without the command line's shortcuts."""
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    argv = [str(REPO / "hybridq" / "train.py"), *args]  # sys.argv of `python -m hybridq.train`
    code = f"import sys; sys.argv = {argv!r}; from hybridq import train; train.main()"
    return subprocess.run([sys.executable, "-c", code], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=300)  # fmt: skip


def test_help_lists_what_plain_hydra_lists(tmp_path):
    # `--help` builds Hydra's group listing from one copy of the config repository, not ~64
    shown = {}
    for args in (["--help"], ["--hydra-help"], ["env=static8", "agent=q", "--help"]):
        fast, plain = _train(args, tmp_path), _plain_hydra(args, tmp_path)
        assert fast.returncode == plain.returncode == 0, (fast.stderr, plain.stderr)
        assert fast.stdout == plain.stdout
        shown[args[0]] = fast.stdout
    assert "env: corridor20, crowd_arena," in shown["--help"] and " dynamic35," in shown["--help"]
    assert "launcher: basic" in shown["--hydra-help"]
    assert "name: static8" in shown["env=static8"]
