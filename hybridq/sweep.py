"""Summarise a Hydra multirun: `python -m hybridq.sweep MULTIRUN_DIR [--out DIR]`.

A multirun (`python -m hybridq.train -m env=static8,static35 agent=q,hybrid seed=0,1,2`) leaves
one job folder per combination under `multirun/DATE/TIME/N/`, each with `.hydra/overrides.yaml`
and, when the job finished, `eval.json`. This tool reads them all, groups the jobs by the swept
parameters other than `seed`, and writes into `--out` (default: the multirun folder):

- `sweep.csv`: one row per setting, mean and std over seeds of success_rate, mean_steps,
  optimality_ratio, train_seconds and of the sweep objective (what `hybridq.train.main` returns),
  the number of seeds that finished, and which row is the best;
- `sweep.md`: the same as a Markdown table, the best setting (highest success rate, then fewest
  mean steps), and the jobs that failed (no `eval.json`; with the error their `train.log` holds)
  or never started (combinations of the basic sweeper's grid in `multirun.yaml` without a job
  folder);
- `sweep.png`: the objective (mean +- std over seeds) against each swept parameter, one line per
  combination of the other swept parameters.

TensorBoard: every job writes its hparams under its own `tb/`, so
`tensorboard --logdir MULTIRUN_DIR` lists all jobs in the HParams view.

Also here: `thread_budget_warning`, the check that a parallel launcher's jobs times torch threads
does not exceed the cores.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import statistics
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from omegaconf import OmegaConf

from hybridq.records.run_folder import EVAL_JSON

SEED_KEY = "seed"
METRICS = ("success_rate", "mean_steps", "optimality_ratio", "train_seconds")
FORMATS = {
    "success_rate": ".3f",
    "mean_steps": ".1f",
    "optimality_ratio": ".3f",
    "train_seconds": ".1f",
    "objective": ".4f",
}
SWEEP_MD, SWEEP_CSV, SWEEP_PNG = "sweep.md", "sweep.csv", "sweep.png"
MULTIRUN_YAML = "multirun.yaml"


class SweepError(RuntimeError):
    """A multirun folder that cannot be summarised (missing, or holds no jobs)."""


@dataclass
class Job:
    """One job of the sweep: found on disk (`path`) or expected from the grid but missing."""

    overrides: list[str]
    params: dict[str, str]
    num: int | None = None
    path: Path | None = None
    result: dict | None = None
    objective: float | None = None
    problem: str | None = None  # why there is no result

    @property
    def label(self) -> str:
        where = self.path.name if self.path is not None else "-"
        return f"job {self.num if self.num is not None else '?'} ({where})"


@dataclass
class Group:
    """The jobs of one setting: same values of the swept keys, any seed."""

    key: tuple[str, ...]
    jobs: list[Job] = field(default_factory=list)

    @property
    def done(self) -> list[Job]:
        return [j for j in self.jobs if j.result is not None]

    def values(self, metric: str) -> list[float]:
        out = []
        for j in self.done:
            v = j.objective if metric == "objective" else j.result.get(metric)
            if v is not None and not (isinstance(v, float) and math.isnan(v)):
                out.append(float(v))
        return out

    def mean(self, metric: str) -> float:
        v = self.values(metric)
        return statistics.fmean(v) if v else math.nan

    def std(self, metric: str) -> float:
        v = self.values(metric)
        return statistics.stdev(v) if len(v) > 1 else math.nan  # sample std over seeds

    def seeds(self) -> list[str]:
        return [j.params.get(SEED_KEY, "?") for j in self.done]


@dataclass
class Sweep:
    root: Path
    jobs: list[Job]  # found and missing, in job order
    keys: list[str]  # swept keys other than the seed, in override order
    groups: list[Group]
    objective_name: str

    @property
    def failed(self) -> list[Job]:
        return [j for j in self.jobs if j.path is not None and j.result is None]

    @property
    def missing(self) -> list[Job]:
        return [j for j in self.jobs if j.path is None]

    @property
    def finished(self) -> list[Job]:
        return [j for j in self.jobs if j.result is not None]

    def best(self, groups: list[Group] | None = None) -> Group | None:
        """Highest mean success rate, then fewest mean steps (no steps: last); first on ties."""
        ranked = [g for g in (self.groups if groups is None else groups) if g.done]
        if not ranked:
            return None

        def rank(g: Group) -> tuple[float, float]:
            success, steps = g.mean("success_rate"), g.mean("mean_steps")
            return (
                -(success if not math.isnan(success) else -1.0),
                steps if not math.isnan(steps) else math.inf,
            )

        return min(ranked, key=rank)


# --------------------------------------------------------------------------------------------
# Reading a multirun folder
# --------------------------------------------------------------------------------------------


def _parser():
    from hydra.core.override_parser.overrides_parser import OverridesParser

    return OverridesParser.create()


def parse_overrides(overrides: list[str]) -> dict[str, str]:
    """`["env=static8", "+agent.x=1"]` -> `{"env": "static8", "agent.x": "1"}` (Hydra's parser)."""
    parser = _parser()
    params: dict[str, str] = {}
    for text in overrides:
        try:
            o = parser.parse_override(text)
        except Exception:  # not Hydra syntax after all: split at the first '='
            key, _, value = text.partition("=")
            params[key.lstrip("+~")] = value
            continue
        key = o.key_or_group + (f"@{o.package}" if o.package else "")
        params[key] = "~" if o.is_delete() else o.get_value_element_as_str()
    return params


def expected_overrides(root: Path) -> list[list[str]] | None:
    """The jobs the basic sweeper launched for `root/multirun.yaml`, in job order (None: unknown,
    e.g. another sweeper, or no multirun.yaml)."""
    path = root / MULTIRUN_YAML
    if not path.is_file():
        return None
    try:
        from hydra._internal.core_plugins.basic_sweeper import BasicSweeper

        hydra_cfg = OmegaConf.load(path).hydra
        sweeper = OmegaConf.select(hydra_cfg, "sweeper._target_", default="")
        if not str(sweeper).endswith("BasicSweeper"):
            return None
        params = OmegaConf.select(hydra_cfg, "sweeper.params", default=None) or {}
        arguments = [f"{k}={v}" for k, v in params.items()]
        arguments += list(OmegaConf.select(hydra_cfg, "overrides.task", default=[]) or [])
        batches = BasicSweeper.split_arguments(_parser().parse_overrides(arguments), None)
    except Exception:  # an unreadable multirun.yaml or a sweep the basic grid cannot expand
        return None
    return [list(job) for batch in batches for job in batch]


def _read_job(job_dir: Path, objective_fn) -> Job:
    hydra_dir = job_dir / ".hydra"
    overrides = [str(o) for o in (OmegaConf.load(hydra_dir / "overrides.yaml") or [])]
    job = Job(overrides=overrides, params=parse_overrides(overrides), path=job_dir)
    hydra_yaml = hydra_dir / "hydra.yaml"
    if hydra_yaml.is_file():
        num = OmegaConf.select(OmegaConf.load(hydra_yaml), "hydra.job.num", default=None)
        job.num = int(num) if num is not None else None
    if job.num is None and job_dir.name.isdigit():
        job.num = int(job_dir.name)
    eval_path = job_dir / EVAL_JSON
    if not eval_path.is_file():
        error = job_error(job_dir)
        job.problem = (
            f"failed: {error}" if error else f"no {EVAL_JSON} (failed, killed or still running)"
        )
        return job
    try:
        job.result = json.loads(eval_path.read_text())
    except (OSError, ValueError) as exc:
        job.problem = f"unreadable {EVAL_JSON}: {exc}"
        return job
    objective_name = "success_rate"
    config_yaml = hydra_dir / "config.yaml"
    if config_yaml.is_file():
        objective_name = str(OmegaConf.load(config_yaml).get("objective", objective_name))
    try:
        job.objective = objective_fn(job.result, objective_name)
    except (KeyError, TypeError, ValueError):
        job.objective = None
    return job


JOB_LOG = "train.log"  # Hydra's log of the job (hydra.job.name is train)
_ERROR_MARK = "][ERROR] - "  # Hydra's log format: [time][logger][LEVEL] - message


def job_error(job_dir: Path) -> str | None:
    """The last error line the job logged (`hybridq.train` logs its `error:` line there)."""
    path = job_dir / JOB_LOG
    try:
        lines = path.read_text(errors="replace").splitlines()
    except OSError:
        return None
    errors = [ln.split(_ERROR_MARK, 1)[1] for ln in lines if _ERROR_MARK in ln]
    return errors[-1].strip() if errors else None


def find_job_dirs(root: Path) -> list[Path]:
    """Folders under `root` that hold a Hydra job (`.hydra/overrides.yaml`)."""
    dirs = [
        p.parent.parent
        for p in root.rglob(".hydra/overrides.yaml")
        if ".submitit" not in p.relative_to(root).parts
    ]
    return sorted(set(dirs), key=lambda p: (len(p.parts), _natural(p.name), str(p)))


def _natural(name: str) -> tuple[int, int | str]:
    return (0, int(name)) if name.isdigit() else (1, name)


def _objective_fn():
    from hybridq.train import objective

    return objective


def load_sweep(root: Path | str, objective_fn=None) -> Sweep:
    """Read every job under `root`; raise `SweepError` if it is not a folder or holds no jobs."""
    root = Path(root)
    if not root.is_dir():
        raise SweepError(f"{root}: not a folder")
    if (root / ".hydra" / "overrides.yaml").is_file():
        raise SweepError(
            f"{root}: a single run's folder, not a multirun's; pass the multirun folder that "
            "holds the jobs (multirun/DATE/TIME), or a folder of several runs"
        )
    job_dirs = find_job_dirs(root)
    if not job_dirs:
        raise SweepError(f"{root}: no jobs (no */.hydra/overrides.yaml below it)")
    objective_fn = objective_fn or _objective_fn()
    found = [_read_job(d, objective_fn) for d in job_dirs]

    jobs = list(found)
    expected = expected_overrides(root)
    if expected is not None:
        have = {tuple(j.overrides) for j in found}
        for num, overrides in enumerate(expected):
            if tuple(overrides) not in have:
                jobs.append(
                    Job(
                        overrides=overrides,
                        params=parse_overrides(overrides),
                        num=num,
                        problem="never started (no job folder)",
                    )
                )
    jobs.sort(key=lambda j: (j.num is None, j.num if j.num is not None else 0, str(j.path)))

    order: list[str] = []
    for j in jobs:
        order += [k for k in j.params if k not in order]
    keys = [
        k
        for k in order
        if k != SEED_KEY and len({j.params.get(k) for j in jobs}) > 1  # varies across jobs
    ]
    groups: dict[tuple[str, ...], Group] = {}
    for j in jobs:
        key = tuple(j.params.get(k, "") for k in keys)
        groups.setdefault(key, Group(key)).jobs.append(j)

    names = {
        str(OmegaConf.load(p).get("objective", "success_rate"))
        for p in (d / ".hydra" / "config.yaml" for d in job_dirs)
        if p.is_file()
    }
    objective_name = ", ".join(sorted(names)) if names else "success_rate"
    return Sweep(root, jobs, keys, list(groups.values()), objective_name)


# --------------------------------------------------------------------------------------------
# Writing the report
# --------------------------------------------------------------------------------------------


def _fmt(value: float, spec: str) -> str:
    return "n/a" if math.isnan(value) else format(value, spec)


def _cell(group: Group, metric: str) -> str:
    spec = FORMATS[metric]
    mean, std = group.mean(metric), group.std(metric)
    if math.isnan(mean):
        return "n/a"
    return f"{mean:{spec}}" if math.isnan(std) else f"{mean:{spec}} ± {std:{spec}}"


def setting_text(sweep: Sweep, group: Group) -> str:
    if not sweep.keys:
        return "(all jobs)"
    return " ".join(f"{k}={v}" for k, v in zip(sweep.keys, group.key, strict=True))


def write_csv(sweep: Sweep, path: Path) -> None:
    best = sweep.best()
    stats = [*METRICS, "objective"]
    with Path(path).open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(
            [*sweep.keys, "n_seeds", "seeds"]
            + [f"{m}_{s}" for m in stats for s in ("mean", "std")]
            + ["best"]
        )
        for g in sweep.groups:
            row: list[Any] = [*g.key, len(g.done), " ".join(g.seeds())]
            for m in stats:
                row += ["" if math.isnan(x) else repr(x) for x in (g.mean(m), g.std(m))]
            w.writerow(row + [int(g is best)])


def markdown(sweep: Sweep) -> str:
    best = sweep.best()
    lines = [
        f"# Sweep {sweep.root}",
        "",
        f"{len(sweep.jobs)} jobs: {len(sweep.finished)} finished, {len(sweep.failed)} failed, "
        f"{len(sweep.missing)} never started. Swept: "
        + (", ".join(sweep.keys) if sweep.keys else "nothing but the seed")
        + f"; mean ± std over seeds (sample std); objective: {sweep.objective_name}.",
        "",
    ]
    head = [*(sweep.keys or ["setting"]), "n seeds", *METRICS, "objective"]
    lines.append("| " + " | ".join(head) + " |")
    lines.append("|" + "|".join("---" for _ in head) + "|")
    for g in sweep.groups:
        cells = list(g.key) if sweep.keys else ["(all jobs)"]
        cells += [str(len(g.done))] + [_cell(g, m) for m in (*METRICS, "objective")]
        if g is best:
            cells = [f"**{c}**" for c in cells]
        lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    if best is None:
        lines.append("Best setting: none (no job finished).")
    else:
        lines.append(
            "Best setting (highest success rate, then fewest steps): "
            f"**{setting_text(sweep, best)}** (success {_cell(best, 'success_rate')}, "
            f"mean steps {_cell(best, 'mean_steps')}, {len(best.done)} seeds)."
        )
    if best is not None and "env" in sweep.keys:  # settings are only comparable on one map
        i = sweep.keys.index("env")
        for env in dict.fromkeys(g.key[i] for g in sweep.groups):
            top = sweep.best([g for g in sweep.groups if g.key[i] == env])
            if top is not None:
                lines.append(
                    f"- best on env={env}: {setting_text(sweep, top)} (success "
                    f"{_cell(top, 'success_rate')}, mean steps {_cell(top, 'mean_steps')})"
                )
    if sweep.failed or sweep.missing:
        lines += ["", "## Jobs without a result", ""]
        for j in [*sweep.failed, *sweep.missing]:
            lines.append(f"- {j.label}: {j.problem}: `{' '.join(j.overrides)}`")
    lines += [
        "",
        f"Per-job records: `{sweep.root}/N/` (eval.json, episodes.csv, tb/). "
        f"HParams of all jobs: `tensorboard --logdir {sweep.root}`.",
        "",
    ]
    return "\n".join(lines)


def _as_numbers(values: list[str]) -> list[float] | None:
    try:
        return [float(v) for v in values]
    except ValueError:
        return None


def plot(sweep: Sweep, path: Path) -> None:
    """The objective against each swept parameter, one line per setting of the others."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = sweep.keys or [None]
    fig, axes = plt.subplots(
        1, len(panels), figsize=(5.5 * len(panels), 4.2), squeeze=False, constrained_layout=True
    )
    for ax, x_key in zip(axes[0], panels, strict=True):
        if x_key is None:  # only seeds (or nothing) swept: one point per job
            done = sweep.finished
            xs = [j.params.get(SEED_KEY, str(j.num)) for j in done]
            # seeds are replicates, not an axis: points, no line between them
            ax.plot(range(len(xs)), [j.objective for j in done], "o", label="jobs")
            ax.set_xticks(range(len(xs)), xs)
            ax.set_xlabel(SEED_KEY)
            continue
        i = sweep.keys.index(x_key)
        others = [k for k in sweep.keys if k != x_key]
        x_values = list(dict.fromkeys(g.key[i] for g in sweep.groups))
        numbers = _as_numbers(x_values)
        if numbers is not None:
            x_values = [v for _, v in sorted(zip(numbers, x_values, strict=True))]
            pos = dict(zip(x_values, sorted(numbers), strict=True))
        else:
            pos = {v: float(n) for n, v in enumerate(x_values)}
        lines: dict[tuple[str, ...], list[Group]] = {}
        for g in sweep.groups:
            rest = tuple(v for k, v in zip(sweep.keys, g.key, strict=True) if k != x_key)
            lines.setdefault(rest, []).append(g)
        for rest, groups in lines.items():
            pts = sorted(
                (pos[g.key[i]], g.mean("objective"), g.std("objective"))
                for g in groups
                if g.done and not math.isnan(g.mean("objective"))
            )
            if not pts:
                continue
            label = ", ".join(f"{k}={v}" for k, v in zip(others, rest, strict=True)) or "all"
            ax.errorbar(
                [p[0] for p in pts],
                [p[1] for p in pts],
                yerr=[0.0 if math.isnan(p[2]) else p[2] for p in pts],
                marker="o",
                # a line between categories (q, hybrid) would suggest values in between
                linestyle="-" if numbers is not None else "none",
                capsize=3,
                label=label,
            )
        if numbers is None:
            ax.set_xticks(list(pos.values()), list(pos))
            ax.margins(x=0.15)
        ax.set_xlabel(x_key)
        if len(lines) > 1 or others:
            ax.legend(fontsize="small" if len(lines) <= 8 else "x-small")
    for ax in axes[0]:
        ax.set_ylabel(f"objective ({sweep.objective_name}), mean ± std over seeds")
        ax.grid(alpha=0.3)
    name = "/".join(sweep.root.parts[-2:])
    fig.suptitle(f"sweep {name}: {len(sweep.finished)}/{len(sweep.jobs)} jobs finished")
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_report(sweep: Sweep, out: Path) -> dict[str, Path]:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"md": out / SWEEP_MD, "csv": out / SWEEP_CSV, "png": out / SWEEP_PNG}
    paths["md"].write_text(markdown(sweep))
    write_csv(sweep, paths["csv"])
    plot(sweep, paths["png"])
    return paths


# --------------------------------------------------------------------------------------------
# Cores vs jobs x threads
# --------------------------------------------------------------------------------------------


def parallel_jobs(launcher_cfg: Any, cores: int) -> int:
    """How many jobs a launcher config runs at once on this machine (1: one after another)."""
    target = str(launcher_cfg.get("_target_", ""))
    if not target.endswith("JoblibLauncher"):
        return 1
    n_jobs = int(launcher_cfg.get("n_jobs", -1) or 1)
    return max(1, min(cores, cores + 1 + n_jobs) if n_jobs < 0 else n_jobs)  # joblib's rule


def thread_budget_warning(launcher_cfg: Any, num_threads: int, cores: int | None = None):
    """A warning text when parallel jobs x torch threads exceed the cores, else None.

    `launcher_cfg` is `HydraConfig.get().launcher`; only the joblib launcher runs several jobs
    on this machine at once (SLURM jobs get `cpus_per_task` each).
    """
    cores = cores or os.cpu_count() or 1
    jobs = parallel_jobs(launcher_cfg, cores)
    if jobs * num_threads <= cores:
        return None
    threads, n_jobs = max(1, cores // jobs), max(1, cores // num_threads)
    return (
        f"{jobs} parallel jobs x num_threads={num_threads} = {jobs * num_threads} threads on "
        f"{cores} cores: pass num_threads={threads} (or hydra.launcher.n_jobs={n_jobs})"
    )


# --------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m hybridq.sweep",
        description="Summarise a Hydra multirun folder: sweep.md, sweep.csv, sweep.png.",
    )
    ap.add_argument("multirun_dir", type=Path, help="e.g. multirun/2026-01-01/12-00-00")
    ap.add_argument("--out", type=Path, default=None, help="output folder (default: the same)")
    args = ap.parse_args(argv)
    try:
        sweep = load_sweep(args.multirun_dir)
    except SweepError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    paths = write_report(sweep, args.out or args.multirun_dir)
    print(paths["md"].read_text(), end="")
    print(f"wrote {paths['md']}, {paths['csv']}, {paths['png']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
