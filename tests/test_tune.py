"""hybridq-tune (hybridq.tune): the search-space file, a study that runs and prints a train
command reproducing its best trial, pruning on the periodic evaluations, a killed run continued
from its checkpoint, and two processes sharing one study."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

optuna = pytest.importorskip("optuna")

from hybridq.tune import SpaceError, load_space, train_command, trial_overrides  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
# tiny trials: static8, a few hundred episodes, small evaluations
TINY = """\
study: tiny
overrides:
  - env=static8
  - agent=hybrid
  - agent.episodes={episodes}
  - num_envs=16
  - eval_every={eval_every}
  - periodic_eval_episodes=8
  - eval_episodes=8
  - checkpoint_every=20
  - checkpoint_min_seconds=0
  - settle_evals=0
sampler: {{name: random}}
pruner: {{name: {pruner}}}
params:
  agent.alpha: {{type: float, low: 0.05, high: 0.5, log: true}}
  agent.learn_guided: {{type: categorical, choices: [true, false]}}
"""


def _space(tmp_path: Path, episodes: int = 100, eval_every: int = 50, pruner: str = "none"):
    path = tmp_path / "space.yaml"
    path.write_text(TINY.format(episodes=episodes, eval_every=eval_every, pruner=pruner))
    return path


def _tune(cwd: Path, *args: str, **kw) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "hybridq.tune", *args], cwd=cwd, stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, text=True, **kw,
    )  # fmt: skip


def _study(cwd: Path, name: str = "tiny"):
    url = f"sqlite:///{cwd / 'outputs' / 'tune' / name / 'study.db'}"
    return optuna.load_study(study_name=name, storage=url)


def test_the_shipped_space_loads_and_composes(tmp_path, monkeypatch):
    from hybridq.conf import CONF_DIR

    from hybridq.tune import check_space

    monkeypatch.chdir(tmp_path)  # by name, from any folder: the installed package's file
    space = load_space("hybrid")
    assert space.path == CONF_DIR / "tune" / "hybrid.yaml"
    assert space.study == "hybrid-dynamic35" and space.sampler["name"] == "tpe"
    assert {p.key for p in space.params} >= {"agent.alpha", "agent.gamma"}
    assert check_space(space, []) == "success_rate"


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("study: a\nparams: {agent.alpha: {type: float, low: 1, high: 0}}", "low \\(1\\) must be"),
        ("study: a\nparams: {agent.alpha: {type: normal}}", "needs type"),
        ("study: a\nparams: {x: {type: float, low: 0, high: 1, log: true}}", "log needs low > 0"),
        ("study: a\nparams: {}", "params must map"),
        ("study: a\nwhat: 1\nparams: {x: {type: int, low: 0, high: 2}}", "unknown key\\(s\\) what"),
        ("study: [a\n", "not valid YAML"),
    ],
)
def test_bad_spaces_name_the_file_and_key(tmp_path, text, message):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(SpaceError, match=message):
        load_space(path)


def test_a_bad_key_is_one_error_line_before_any_trial(tmp_path):
    path = _space(tmp_path)
    path.write_text(path.read_text().replace("agent.alpha:", "agent.alhpa:"))
    proc = _tune(tmp_path, str(path), "--trials", "1")
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 2
    assert err.count("\n") == 1 and err.startswith("error:") and "alhpa" in err
    assert not (tmp_path / "outputs" / "tune" / "tiny" / "trial-0000").exists()


def test_overrides_and_command_write_floats_exactly():
    space = load_space(REPO / "conf" / "tune" / "hybrid.yaml")
    over = trial_overrides(space, {"agent.alpha": 0.1 + 0.2, "agent.learn_guided": False})
    assert over[-2:] == ["agent.alpha=0.30000000000000004", "agent.learn_guided=false"]
    assert train_command(["a=1", "b=x y"]) == "hybridq-train a=1 'b=x y'"
    # a key the command line sets again: only the value that applies
    assert train_command(["a=1", "c=2", "a=3"]) == "hybridq-train c=2 a=3"


def test_overrides_may_come_after_the_options():
    from hybridq.tune import parse_args

    args = parse_args(["hybrid", "--trials", "3", "agent.episodes=400", "eval_every=200"])
    assert args.trials == 3 and args.overrides == ["agent.episodes=400", "eval_every=200"]


def _tune_here(tmp_path: Path, monkeypatch, space: Path, *args: str) -> list[str]:
    """hybridq-tune in this process (no start-up per run), from `tmp_path`."""
    from hybridq.tune import parse_args, tune

    monkeypatch.chdir(tmp_path)
    return tune(parse_args([str(space), *args]))


@pytest.mark.filterwarnings("ignore:Target and region quantiles")  # 3 trials: PED-ANOVA
def test_study_runs_and_its_train_command_reproduces_the_best_trial(tmp_path, monkeypatch):
    from hybridq.config.schema import compose_config
    from hybridq.train import train

    lines = _tune_here(tmp_path, monkeypatch, _space(tmp_path), "--trials", "3", "--seed", "0")
    study = _study(tmp_path)
    assert len(study.get_trials(states=(optuna.trial.TrialState.COMPLETE,))) == 3
    (line,) = [x for x in lines if x.startswith("train it again: ")]
    command = line.removeprefix("train it again: ").split()
    assert command[0] == "hybridq-train"
    assert (tmp_path / "outputs" / "tune" / "tiny" / "importance.png").stat().st_size > 1000
    assert "best trial" in (tmp_path / "outputs" / "tune" / "tiny" / "summary.txt").read_text()
    # the printed command trains the best trial's run again: the same result
    again = train(compose_config([*command[1:], "progress_bar=false"]), tmp_path / "again")
    best = json.loads((Path(study.best_trial.user_attrs["run_dir"]) / "eval.json").read_text())
    for key in ("success_rate", "mean_steps", "env_steps", "episodes"):
        assert again[key] == best[key]
    # the same command again: the study holds its 3 finished trials, nothing more is trained
    _tune_here(tmp_path, monkeypatch, _space(tmp_path), "--trials", "3")
    assert len(study.get_trials()) == 3


def test_trials_are_pruned_on_the_periodic_evaluations(tmp_path, monkeypatch):
    # median rule, no warm-up: a trial below the median of earlier ones at an evaluation stops
    # (dynamic5x16, where the hybrid has to learn: the guidance alone gives 50%)
    path = _space(tmp_path, episodes=160, eval_every=20, pruner="median")
    text = path.read_text().replace("{name: median}", "{name: median, n_startup_trials: 1}")
    path.write_text(
        text.replace("env=static8", "env=dynamic5x16")
        + "  agent.eps_start: {type: float, low: 0.01, high: 1.0}\n"
    )
    _tune_here(tmp_path, monkeypatch, path, "--trials", "5", "--seed", "0")
    trials = _study(tmp_path).get_trials()
    assert all(len(t.intermediate_values) >= 1 for t in trials)
    for t in trials:  # reported at the eval_every points: one past each multiple of 20 episodes
        steps = sorted(t.intermediate_values)
        assert [s // 20 for s in steps] == list(range(1, len(steps) + 1))
    pruned = [t for t in trials if t.state == optuna.trial.TrialState.PRUNED]
    assert pruned  # (the sampler's seed fixes the trials, and training is deterministic)
    for t in pruned:  # stopped at that evaluation, with its records
        episodes = (Path(t.user_attrs["run_dir"]) / "episodes.csv").read_text()
        assert len(episodes.splitlines()) - 1 < 160


@pytest.mark.slow
def test_a_killed_study_continues_its_trial_from_the_checkpoint(tmp_path):
    path = _space(tmp_path, episodes=6000, eval_every=0)
    args = [str(path), "--trials", "1", "--heartbeat", "1", "--seed", "0"]
    proc = _tune(tmp_path, *args, start_new_session=True)
    ckpt = tmp_path / "outputs" / "tune" / "tiny" / "trial-0000" / "q_table.pt"
    deadline = time.monotonic() + 300
    while not ckpt.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    assert ckpt.exists() and proc.poll() is None, "the trial ended before it could be killed"
    os.killpg(proc.pid, signal.SIGKILL)
    proc.communicate()
    time.sleep(3.5)  # past the grace period: the next start fails the trial and queues it
    proc = _tune(tmp_path, *args)
    out, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err
    trials = _study(tmp_path).get_trials()
    assert [t.state.name for t in trials] == ["FAIL", "COMPLETE"]
    retry = trials[1]
    assert retry.system_attrs["failed_trial"] == 0 and retry.params == trials[0].params
    assert retry.user_attrs["run_dir"] == trials[0].user_attrs["run_dir"]
    run = Path(retry.user_attrs["run_dir"])
    assert "continues" in (run / "train.log").read_text()
    rows = (run / "episodes.csv").read_text().splitlines()
    assert len(rows) - 1 == 6000  # the records of one whole run, not two


@pytest.mark.slow
def test_two_processes_share_one_study(tmp_path):
    path = str(_space(tmp_path, episodes=100))
    procs = [_tune(tmp_path, path, "--trials", "6", "--seed", str(s)) for s in (0, 1)]
    for proc in procs:
        _, err = proc.communicate(timeout=600)
        assert proc.returncode == 0, err
    trials = _study(tmp_path).get_trials(states=(optuna.trial.TrialState.COMPLETE,))
    assert 6 <= len(trials) <= 7  # each stops once the study holds 6 (one may be under way)
    workers = {t.user_attrs["worker"] for t in trials}
    assert len(workers) == 2, workers
    assert len({t.user_attrs["run_dir"] for t in trials}) == len(trials)
