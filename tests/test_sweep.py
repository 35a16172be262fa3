"""Sweeps through Hydra's own machinery: basic, joblib and submitit_local launchers, the
`hybridq.sweep` report on their output, TensorBoard's view of the hparams, the SLURM config."""

from __future__ import annotations

import csv
import json
import os
import shutil
import statistics
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from hybridq.conf import CONF_DIR
from omegaconf import OmegaConf

from hybridq import sweep as sweep_mod
from hybridq.train import objective

SMALL = ["agent.episodes=200", "eval_episodes=8", "progress_bar=false"]
METRICS = ("success_rate", "mean_steps", "optimality_ratio", "train_seconds")

# A Hydra callback that records what the task function returned (the JobReturn a sweeper sees).
RECORDER = textwrap.dedent(
    """
    import json
    from pathlib import Path

    from hydra.experimental.callback import Callback


    class RecordReturn(Callback):
        def on_job_end(self, config, job_return, **kwargs):
            out = Path(config.hydra.runtime.output_dir) / "job_return.json"
            done = job_return.status.name == "COMPLETED"
            value = job_return.return_value if done else None
            out.write_text(json.dumps({"status": job_return.status.name, "value": value}))
    """
)


def multirun(sweep_dir: Path, *overrides: str, env: dict | None = None, timeout: float = 240):
    cmd = [sys.executable, "-m", "hybridq.train", "-m", *overrides, *SMALL]
    cmd.append(f"hydra.sweep.dir={sweep_dir}")
    proc = subprocess.run(
        cmd,
        cwd=sweep_dir.parent,
        env={**os.environ, **(env or {})},
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


def job_dirs(sweep_dir: Path) -> list[Path]:
    return sorted((p for p in sweep_dir.iterdir() if p.name.isdigit()), key=lambda p: int(p.name))


def overrides_of(job: Path) -> dict[str, str]:
    return sweep_mod.parse_overrides(list(OmegaConf.load(job / ".hydra" / "overrides.yaml")))


def eval_of(job: Path) -> dict:
    return json.loads((job / "eval.json").read_text())


def check_report(sweep_dir: Path, out: Path, group_keys: list[str]) -> list[dict]:
    """Run `python -m hybridq.sweep` in-process; its numbers must equal the jobs' eval.json."""
    assert sweep_mod.main([str(sweep_dir), "--out", str(out)]) == 0
    for name in ("sweep.md", "sweep.csv", "sweep.png"):
        assert (out / name).stat().st_size > 0, name
    with (out / "sweep.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    groups: dict[tuple, list[dict]] = {}
    for job in job_dirs(sweep_dir):
        params = overrides_of(job)
        groups.setdefault(tuple(params[k] for k in group_keys), []).append(eval_of(job))
    assert len(rows) == len(groups)
    for row in rows:
        results = groups[tuple(row[k] for k in group_keys)]
        assert int(row["n_seeds"]) == len(results)
        for m in (*METRICS, "objective"):
            if m == "objective":
                values = [objective(r, "success_rate") for r in results]
            else:
                values = [r[m] for r in results if r[m] is not None]
            if not values:
                assert row[f"{m}_mean"] == "", m
                continue
            assert float(row[f"{m}_mean"]) == pytest.approx(statistics.fmean(values), abs=1e-12)
            if len(values) > 1:
                assert float(row[f"{m}_std"]) == pytest.approx(statistics.stdev(values), abs=1e-12)
    best = [r for r in rows if r["best"] == "1"]
    assert len(best) == 1
    top = max(float(r["success_rate_mean"]) for r in rows)
    assert float(best[0]["success_rate_mean"]) == top
    md = (out / "sweep.md").read_text()
    assert "| n seeds | success_rate | mean_steps | optimality_ratio | train_seconds |" in md
    assert "Best setting" in md
    return rows


# --------------------------------------------------------------------------------------------
# Basic launcher: 2 agents x 2 seeds
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def basic_sweep(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("basic")
    (root / "record_return.py").write_text(RECORDER)
    sweep_dir = root / "sweep"
    multirun(
        sweep_dir,
        "env=static8",
        "agent=q,hybrid",
        "seed=0,1",
        "+hydra.callbacks.record._target_=record_return.RecordReturn",
        env={
            "PYTHONPATH": os.pathsep.join(filter(None, [str(root), os.environ.get("PYTHONPATH")]))
        },
    )
    return sweep_dir


@pytest.mark.slow
def test_basic_multirun_one_job_folder_per_combination(basic_sweep):
    jobs = job_dirs(basic_sweep)
    assert [j.name for j in jobs] == ["0", "1", "2", "3"]
    combos = set()
    for job in jobs:
        for name in ("eval.json", "episodes.csv", "curves.csv", "q_table.pt", "train.log"):
            assert (job / name).is_file(), (job, name)
        assert any((job / "tb").glob("events.out.tfevents.*"))
        params, result = overrides_of(job), eval_of(job)
        assert (result["agent"], result["env"], str(result["seed"])) == (
            params["agent"],
            params["env"],
            params["seed"],
        )
        assert result["episodes"] == 200 and result["eval_episodes"] == 8
        combos.add((params["agent"], params["seed"]))
    assert combos == {("q", "0"), ("q", "1"), ("hybrid", "0"), ("hybrid", "1")}
    assert not (basic_sweep.parent / "outputs").exists()  # nothing outside the job folders


@pytest.mark.slow
def test_main_returns_the_objective_to_the_sweeper(basic_sweep):
    for job in job_dirs(basic_sweep):
        ret = json.loads((job / "job_return.json").read_text())
        assert ret["status"] == "COMPLETED"
        assert ret["value"] == pytest.approx(objective(eval_of(job), "success_rate"))


@pytest.mark.slow
def test_tensorboard_lists_every_job_with_its_hparams(basic_sweep):
    from tensorboard.backend.event_processing.plugin_event_multiplexer import EventMultiplexer
    from tensorboard.plugins.hparams import metadata, plugin_data_pb2

    mux = EventMultiplexer()
    mux.AddRunsFromDirectory(str(basic_sweep))  # what `tensorboard --logdir SWEEP_DIR` does
    mux.Reload()
    content = mux.PluginRunToTagToContent(metadata.PLUGIN_NAME)
    jobs = job_dirs(basic_sweep)
    assert sorted(content) == sorted(f"{j.name}/tb" for j in jobs)  # run_name="." => no subrun
    for job in jobs:
        tags = content[f"{job.name}/tb"]
        assert metadata.EXPERIMENT_TAG in tags and metadata.SESSION_END_INFO_TAG in tags
        start = plugin_data_pb2.HParamsPluginData.FromString(tags[metadata.SESSION_START_INFO_TAG])
        hp = start.session_start_info.hparams
        params, result = overrides_of(job), eval_of(job)
        assert hp["agent"].string_value == params["agent"]
        assert hp["env"].string_value == params["env"]
        assert hp["seed"].number_value == float(params["seed"])
        metric = mux.Tensors(f"{job.name}/tb", "hparam/success_rate")[0].tensor_proto.float_val[0]
        assert metric == pytest.approx(result["success_rate"])


@pytest.mark.slow
def test_sweep_report_equals_the_jobs_eval_json(basic_sweep, tmp_path):
    rows = check_report(basic_sweep, tmp_path, ["agent"])
    assert {r["agent"] for r in rows} == {"q", "hybrid"}
    assert all(r["seeds"] == "0 1" for r in rows)
    md = (tmp_path / "sweep.md").read_text()
    assert "4 jobs: 4 finished, 0 failed, 0 never started" in md


@pytest.mark.slow
def test_sweep_report_lists_failed_and_missing_jobs(basic_sweep, tmp_path, capsys):
    broken = tmp_path / "sweep"
    shutil.copytree(basic_sweep, broken, ignore=shutil.ignore_patterns("*.pt", "tb"))
    (broken / "1" / "eval.json").unlink()  # a job that failed
    shutil.rmtree(broken / "3")  # a job that never started
    assert sweep_mod.main([str(broken)]) == 0
    md = (broken / "sweep.md").read_text()
    assert "4 jobs: 2 finished, 1 failed, 1 never started" in md
    assert "job 1 (1): no eval.json" in md
    assert "job 3 (-): never started" in md
    with (broken / "sweep.csv").open(newline="") as f:
        assert sorted(int(r["n_seeds"]) for r in csv.DictReader(f)) == [1, 1]
    assert "Best setting" in capsys.readouterr().out


def test_hydra_mode_override_still_sweeps_without_the_mode_compose(tmp_path):
    """`train` skips Hydra's extra compose that only reads `hydra.mode` unless the command line
    may set it: `hydra.mode=MULTIRUN` (no -m) still sweeps, a plain run still runs once."""
    from hybridq.train import _sets_hydra_mode

    assert not _sets_hydra_mode(["env=static8", "agent.alpha=0.2", "hydra.run.dir=x"])
    assert _sets_hydra_mode(["hydra.mode=MULTIRUN"]) and _sets_hydra_mode(["+experiment=a"])
    assert _sets_hydra_mode(["--config-name=mine"]) and _sets_hydra_mode(["-cd", "my_conf"])
    sweep_dir = tmp_path / "sweep"
    cmd = [sys.executable, "-m", "hybridq.train", "env=static8", "seed=0,1", *SMALL]
    cmd += ["hydra.mode=MULTIRUN", f"hydra.sweep.dir={sweep_dir}"]
    proc = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert [overrides_of(j)["seed"] for j in job_dirs(sweep_dir)] == ["0", "1"]


def test_sweep_without_jobs_is_a_one_line_error(tmp_path, capsys):
    assert sweep_mod.main([str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1
    assert sweep_mod.main([str(tmp_path / "nowhere")]) == 2
    assert capsys.readouterr().err.startswith("error: ")


def test_sweep_cli_exit_code(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "hybridq.sweep", str(tmp_path)], capture_output=True, text=True
    )
    assert proc.returncode == 2
    assert proc.stderr.startswith("error: ") and proc.stderr.count("\n") == 1


# --------------------------------------------------------------------------------------------
# Parallel launchers: joblib (this machine) and submitit_local (the cluster code path)
# --------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_joblib_launcher_two_jobs(tmp_path):
    pytest.importorskip("hydra_plugins.hydra_joblib_launcher", reason="extra [joblib] missing")
    sweep_dir = tmp_path / "sweep"
    proc = multirun(
        sweep_dir, "hydra/launcher=joblib_local", "num_threads=1", "env=static8", "agent=q,hybrid"
    )
    assert "Joblib.Parallel(n_jobs=2" in proc.stderr + proc.stdout
    jobs = job_dirs(sweep_dir)
    assert len(jobs) == 2 and all((j / "eval.json").is_file() for j in jobs)
    assert {overrides_of(j)["num_threads"] for j in jobs} == {"1"}
    check_report(sweep_dir, tmp_path / "report", ["agent"])


@pytest.mark.slow
def test_submitit_local_launcher_two_jobs(tmp_path):
    pytest.importorskip("submitit", reason="extra [submitit] missing")
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher", reason="extra [submitit] missing")
    sweep_dir = tmp_path / "sweep"
    multirun(
        sweep_dir,
        "hydra/launcher=submitit_local",
        "hydra.launcher.timeout_min=5",
        "num_threads=1",
        "env=static8",
        "agent=q,hybrid",
    )
    assert (sweep_dir / ".submitit").is_dir()
    jobs = job_dirs(sweep_dir)
    assert len(jobs) == 2 and all((j / "eval.json").is_file() for j in jobs)
    rows = check_report(sweep_dir, tmp_path / "report", ["agent"])
    assert {r["agent"] for r in rows} == {"q", "hybrid"}


# --------------------------------------------------------------------------------------------
# Launcher configs (composed, not launched)
# --------------------------------------------------------------------------------------------


def compose_with_hydra(overrides: list[str]):
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(version_base="1.3", config_dir=str(CONF_DIR)):
        return compose(config_name="config", overrides=overrides, return_hydra_config=True)


def test_joblib_local_config():
    pytest.importorskip("hydra_plugins.hydra_joblib_launcher", reason="extra [joblib] missing")
    cfg = compose_with_hydra(["hydra/launcher=joblib_local"])
    assert cfg.hydra.launcher._target_.endswith("JoblibLauncher")
    assert cfg.hydra.launcher.n_jobs == 2
    assert sweep_mod.parallel_jobs(cfg.hydra.launcher, cores=2) == 2


def test_slurm_config_makes_an_sbatch_script(tmp_path, monkeypatch):
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher", reason="extra [submitit] missing")
    submitit = pytest.importorskip("submitit", reason="extra [submitit] missing")
    cfg = compose_with_hydra(
        ["hydra/launcher=slurm", "num_threads=3", "hydra.launcher.partition=cpu"]
    )
    launcher = cfg.hydra.launcher
    assert launcher._target_.endswith("SlurmLauncher")
    assert launcher.cpus_per_task == 3  # tied to num_threads
    assert (launcher.partition, launcher.timeout_min, launcher.mem_gb) == ("cpu", 60, 4)
    # What SlurmLauncher.launch does with these keys, up to the sbatch script (no cluster here:
    # a stand-in `srun` on PATH passes submitit's check).
    fake_bin = tmp_path / "bin"
    fake_bin.mkdir()
    (fake_bin / "srun").write_text("#!/bin/sh\nexit 0\n")
    (fake_bin / "srun").chmod(0o755)
    monkeypatch.setenv("PATH", f"{fake_bin}{os.pathsep}{os.environ['PATH']}")
    params = {k: launcher[k] for k in launcher if k not in ("_target_", "name", "submitit_folder")}
    executor = submitit.AutoExecutor(
        cluster="slurm",
        folder=tmp_path / "sub",
        slurm_max_num_timeout=params.pop("max_num_timeout"),
    )
    base = {"timeout_min", "cpus_per_task", "gpus_per_node", "tasks_per_node", "mem_gb", "nodes"}
    base |= {"stderr_to_stdout"}
    executor.update_parameters(
        name="train", **{k if k in base else f"slurm_{k}": v for k, v in params.items()}
    )
    script = executor._executor._make_submission_file_text("python -m hybridq.train", "uid")
    for line in ("--cpus-per-task=3", "--partition=cpu", "--time=60", "--mem=4GB"):
        assert f"#SBATCH {line}" in script, script


def test_thread_budget_warning():
    joblib2 = {"_target_": "hydra_plugins.hydra_joblib_launcher.joblib_launcher.JoblibLauncher"}
    joblib2["n_jobs"] = 2
    basic = {"_target_": "hydra._internal.core_plugins.basic_launcher.BasicLauncher"}
    assert sweep_mod.thread_budget_warning(joblib2, num_threads=1, cores=2) is None
    text = sweep_mod.thread_budget_warning(joblib2, num_threads=2, cores=2)
    assert "num_threads=1" in text and "2 cores" in text
    assert sweep_mod.thread_budget_warning(basic, num_threads=2, cores=2) is None
    as_config = OmegaConf.create({**joblib2, "n_jobs": 4})  # HydraConfig.get().launcher
    assert "4 parallel jobs" in sweep_mod.thread_budget_warning(as_config, 1, cores=2)
    assert sweep_mod.parallel_jobs({**joblib2, "n_jobs": -1}, cores=8) == 8
    assert sweep_mod.parallel_jobs({**joblib2, "n_jobs": -2}, cores=8) == 7
    assert sweep_mod.parallel_jobs({**joblib2, "n_jobs": 16}, cores=2) == 16


@pytest.mark.slow
def test_sweep_figure_does_not_join_categories(basic_sweep, tmp_path, monkeypatch):
    """agent=q,hybrid is categorical: its points carry no line (a line suggests values between)."""
    import matplotlib.pyplot as plt

    figures = []
    monkeypatch.setattr(plt, "close", figures.append)
    sweep_mod.plot(sweep_mod.load_sweep(basic_sweep), tmp_path / "sweep.png")
    (fig,) = figures
    lines = [line for ax in fig.axes for line in ax.get_lines() if len(line.get_xdata()) > 1]
    assert lines and all(line.get_linestyle() == "None" for line in lines)
    plt.close(fig)
