"""Plain Q-learning against the A*-guided hybrid, map by map: `python -m hybridq.compare`.

For every map x agent x seed, `train()` runs into its own folder `OUT/MAP/AGENT/seedS/`; then
`OUT/comparison.csv` (one row per map x agent: mean and std over seeds), `OUT/runs.csv` (one row
per run), `OUT/comparison.md` (the table, the report's claims checked against these numbers, the
definitions) and `OUT/compare_MAP.png` (both agents' moving-average return, steps and success
share over episodes) are written. Defaults: the four maps of the report's Part 2, agents q and
hybrid, seeds 0,1,2 and each config's own episodes (10000), which takes under a minute on a
2-core machine (39 s measured). Extra Hydra overrides (e.g. `eval_episodes=100`) apply to every run.

Definitions (also written into comparison.md):

- *episodes until the return settles*: with the per-episode returns in completion order, the
  trailing moving average m over w = min(200, max(1, N // 10)) episodes (`plot.ma_window`), the
  final value f = the mean of the last max(w, N // 10) returns (the tail), and the tolerance
  tol = max(5% of (max m - min m), 4 x std(tail) / sqrt(w)): the number of episodes completed
  when m enters [f - tol, f + tol] for good (the smallest possible value is w). The range term
  scales with how much the curve moved; the noise term (4 standard errors of a w-episode mean)
  keeps a noisy but flat curve from "settling" only at its very end. Same for the steps.
- *episodes until the Q-change settles*: the first logging point after which `train/q_delta` stays
  at or below 10% of its peak for the rest of the run (N if it never does); a curve that is zero
  throughout (the table never changes) settles at the first logging point.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from datetime import datetime
from pathlib import Path

import numpy as np

from hybridq.records.plots import ma_window, moving_average, new_figure, save_figure
from hybridq.records.run_files import load_checkpoint, read_curves, read_episodes
from hybridq.records.run_folder import CURVES_CSV, EPISODES_CSV, EVAL_JSON, CheckpointError

DEFAULT_MAPS = ("static8", "static35", "dynamic5x16", "dynamic35")
DEFAULT_AGENTS = ("q", "hybrid")
DEFAULT_SEEDS = (0, 1, 2)

# The report's own numbers (section 4.3.6, static35, 10000 episodes each).
REPORT_MAP = "static35"
REPORT_SECONDS = {"q": 984.11, "hybrid": 296.23}
REPORT_EPISODES = 10000
REQUIRED_SUCCESS = 0.9  # "got the required result": greedy success rate at least this

SETTLE_REL_TOL = 0.05
SETTLE_NOISE_SIGMAS = 4.0
Q_SETTLE_FRACTION = 0.10
Q_TAIL_FRACTION = 0.10
GREEDY_LEVEL = 0.9  # "greedy success >= 90% from ep": the learning speed, in any reward units
# periodic greedy evaluations of every compared run (train's eval_every, 50 episodes each);
# the runs go all their episodes and end with their last table (the learning curves compared;
# not train's kept table and settled stop)
COMPARE_EVAL_EVERY = 500
COMPARE_RUNS = ("periodic_eval_episodes=50", "keep_best=false", "settle_evals=0")

# (key in the run metrics, column title in comparison.md, format)
METRICS = (
    ("train_seconds", "train s", ".1f"),
    ("env_steps", "env steps", ",.0f"),
    ("steps_per_second", "env steps/s", ",.0f"),
    ("settle_return", "return settles @ ep", ",.0f"),
    ("settle_steps", "steps settle @ ep", ",.0f"),
    ("q_settle", "Q-change settles @ ep", ",.0f"),
    ("q_tail_ratio", "Q-change tail/peak", ".3f"),
    ("greedy_settle", "greedy success >= 90% from ep", ",.0f"),
    ("success_rate", "greedy success", ".0%"),
    ("collision_rate", "greedy collision", ".0%"),
    ("mean_steps", "mean steps", ".1f"),
    ("optimal_steps", "optimal steps", ".1f"),
    ("optimality_ratio", "steps / optimal", ".3f"),
)
SPECS = {key: spec for key, _, spec in METRICS}
EVAL_KEYS = (
    "train_seconds",
    "env_steps",
    "episodes",
    "success_rate",
    "collision_rate",
    "timeout_rate",
    "mean_steps",
    "optimal_steps",
    "optimality_ratio",
)
AGENT_COLOURS = {"q": "tab:red", "hybrid": "tab:blue", "regions": "tab:green"}


class CompareError(ValueError):
    """Bad arguments (unknown map or agent, empty lists)."""


# ---------------------------------------------------------------------------------------------
# Measures


def settle_episode(
    values: Sequence[float],
    window: int | None = None,
    rel_tol: float = SETTLE_REL_TOL,
    noise_sigmas: float = SETTLE_NOISE_SIGMAS,
) -> int:
    """Episodes completed when the trailing moving average enters its final band for good.

    See the module docstring for the definition; returns a count in [window, len(values)].
    """
    x = np.asarray(values, dtype=np.float64)
    n = len(x)
    if n == 0:
        raise ValueError("settle_episode needs at least one value")
    w = min(window or ma_window(n), n)
    m = moving_average(x, w)
    tail = x[-max(w, n // 10) :]
    final = float(tail.mean())
    noise = noise_sigmas * float(tail.std()) / math.sqrt(w)
    tol = max(rel_tol * float(m.max() - m.min()), noise)
    outside = np.nonzero(np.abs(m - final) > tol + 1e-12 * max(1.0, abs(final)))[0]
    first = 0 if len(outside) == 0 else int(outside[-1]) + 1
    return first + w  # m[i] is the average after episode i + w (1-based count)


def q_settle_episode(
    episodes: Sequence[int], q_delta: Sequence[float], fraction: float = Q_SETTLE_FRACTION
) -> int:
    """Episodes at the first logging point after which q_delta stays <= fraction x its peak."""
    q = np.asarray(q_delta, dtype=np.float64)
    if len(q) == 0:
        raise ValueError("q_settle_episode needs at least one logging point")
    peak = float(q.max())
    above = np.nonzero(q > fraction * peak)[0] if peak > 0 else np.empty(0, dtype=int)
    if len(above) == 0:
        return int(episodes[0])
    k = int(above[-1]) + 1
    return int(episodes[k]) if k < len(q) else int(episodes[-1])


def q_tail_ratio(q_delta: Sequence[float], fraction: float = Q_TAIL_FRACTION) -> float:
    """Mean q_delta over the last `fraction` of logging points divided by its peak (0 if flat)."""
    q = np.asarray(q_delta, dtype=np.float64)
    peak = float(q.max()) if len(q) else 0.0
    if peak <= 0:
        return 0.0
    k = max(1, int(round(fraction * len(q))))
    return float(q[-k:].mean() / peak)


def greedy_success_episode(run_dir: Path, episodes: int, level: float = GREEDY_LEVEL) -> int:
    """Episodes completed at the first periodic greedy evaluation (`eval/success_rate` in the
    run's TensorBoard events) from which the greedy success stays >= `level`, up to and
    including the final evaluation (eval.json); `episodes` (the run's count) when it never
    does, or when the run logged no periodic evaluation."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(Path(run_dir) / "tb"), size_guidance={"scalars": 0})
    acc.Reload()
    tags = acc.Tags().get("scalars", [])
    if "eval/success_rate" not in tags or "train/episodes" not in tags:
        return int(episodes)
    at = {e.step: e.value for e in acc.Scalars("train/episodes")}  # env steps -> episodes
    points = [(at.get(e.step), e.value) for e in acc.Scalars("eval/success_rate")]
    final = json.loads((Path(run_dir) / EVAL_JSON).read_text())["success_rate"]
    points = [(int(n), v) for n, v in points if n is not None] + [(int(episodes), final)]
    first = int(episodes)
    for n, v in reversed(points):
        if v < level:
            break
        first = n
    return first


def run_metrics(run_dir: Path) -> dict:
    """One run's numbers: eval.json's, plus the settle measures from its episodes and curves."""
    run_dir = Path(run_dir)
    result = json.loads((run_dir / EVAL_JSON).read_text())
    episodes = read_episodes(run_dir / EPISODES_CSV)
    curves = read_curves(run_dir / CURVES_CSV)
    cfg = load_checkpoint(run_dir)["config"]
    row = {
        "env": result["env"],
        "agent": result["agent"],
        "seed": int(result["seed"]),
        "run_dir": str(run_dir),
        "reward": cfg["agent"]["reward"],
        "num_envs": int(cfg["num_envs"]),
    }
    row.update({k: result.get(k) for k in EVAL_KEYS})
    row["steps_per_second"] = result["env_steps"] / max(result["train_seconds"], 1e-9)
    row["settle_return"] = settle_episode(episodes["return"])
    row["settle_steps"] = settle_episode(episodes["steps"])
    row["q_settle"] = q_settle_episode(curves["episodes"], curves["train/q_delta"])
    row["q_tail_ratio"] = q_tail_ratio(curves["train/q_delta"])
    row["q_delta_zero"] = max(curves["train/q_delta"]) == 0.0
    row["greedy_settle"] = greedy_success_episode(run_dir, result["episodes"])
    return row


def _mean_std(values: list) -> tuple[float | None, float | None, int]:
    v = [float(x) for x in values if x is not None]
    if not v:
        return None, None, 0
    mean = float(np.mean(v))
    std = float(np.std(v, ddof=1)) if len(v) > 1 else None
    return mean, std, len(v)


def aggregate(runs: list[dict]) -> list[dict]:
    """One row per (env, agent), in first-seen order: mean and std (ddof 1) over seeds."""
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in runs:
        groups.setdefault((r["env"], r["agent"]), []).append(r)
    rows = []
    for (env, agent), rs in groups.items():
        row = {
            "env": env,
            "agent": agent,
            "seeds": ",".join(str(r["seed"]) for r in rs),
            "n_seeds": len(rs),
            "episodes": rs[0]["episodes"],
            "reward": rs[0]["reward"],
            "q_delta_zero": all(r["q_delta_zero"] for r in rs),
        }
        for key in [k for k, *_ in METRICS] + ["timeout_rate"]:
            mean, std, n = _mean_std([r[key] for r in rs])
            row[f"{key}_mean"], row[f"{key}_std"], row[f"{key}_n"] = mean, std, n
        rows.append(row)
    return rows


# ---------------------------------------------------------------------------------------------
# The report's claims, decided from the numbers


def _verdict(q: dict, h: dict, key: str) -> tuple[str, str]:
    """Is the hybrid's `key` lower than q's? Returns (verdict, the numbers)."""
    qm, qs = q[f"{key}_mean"], q[f"{key}_std"]
    hm, hs = h[f"{key}_mean"], h[f"{key}_std"]
    if qm is None or hm is None:
        return "undecided", "n/a"
    overlap = abs(qm - hm) <= (qs or 0.0) + (hs or 0.0)
    if hm < qm:
        verdict = "holds (spreads overlap)" if overlap else "holds"
    elif hm > qm:
        verdict = "fails (spreads overlap)" if overlap else "fails"
    else:
        verdict = "fails (equal)"
    spec = SPECS[key]
    return verdict, f"hybrid {hm:{spec}} vs q {qm:{spec}}"


def claims(rows: list[dict]) -> list[dict]:
    """Per map with both q and hybrid: the report's claims (SPEC 9) checked."""
    by = {(r["env"], r["agent"]): r for r in rows}
    out = []
    for env in dict.fromkeys(r["env"] for r in rows):
        q, h = by.get((env, "q")), by.get((env, "hybrid"))
        if q is None or h is None:
            continue
        c = {"env": env}
        for name, key in (
            ("faster", "train_seconds"),
            ("settle_return", "settle_return"),
            ("settle_steps", "settle_steps"),
            ("q_flatter", "q_settle"),
            ("greedy_sooner", "greedy_settle"),
        ):
            c[name], c[f"{name}_numbers"] = _verdict(q, h, key)
        if h["q_delta_zero"]:
            c["q_flatter_numbers"] += " (hybrid's table never changes)"
        c["time_ratio"] = q["train_seconds_mean"] / max(h["train_seconds_mean"], 1e-9)
        c["q_success"], c["hybrid_success"] = q["success_rate_mean"], h["success_rate_mean"]
        out.append(c)
    return out


# ---------------------------------------------------------------------------------------------
# Writing


def _fmt(mean, std, spec: str, n_seeds: int) -> str:
    if mean is None:
        return "n/a"
    text = format(mean, spec)
    if n_seeds > 1 and std is not None:
        text += " ± " + format(std, spec)
    return text


def _csv_value(v):
    return "" if v is None else v


def write_csv(path: Path, rows: list[dict]) -> Path:
    fields = list(dict.fromkeys(k for r in rows for k in r))
    with Path(path).open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        for r in rows:
            w.writerow({k: _csv_value(r.get(k)) for k in fields})
    return Path(path)


def _timing(info: dict) -> str:
    """The grid's wall time when it was timed (`compare`), else the runs' summed training time
    (tables written from finished runs, e.g. by the notebook)."""
    wall = info.get("wall_seconds")
    if wall is not None and math.isfinite(wall):
        return f"Total wall time of the grid: {wall:.0f} s"
    return f"Training time of the runs (sum, without evaluation): {info['train_seconds']:.0f} s"


def markdown(rows: list[dict], checks: list[dict], info: dict) -> str:
    n_seeds = max((r["n_seeds"] for r in rows), default=0)
    head = ["env", "agent", *(title for _, title, _ in METRICS)]
    lines = [
        "# Plain Q-learning vs A*-guided hybrid",
        "",
        f"Maps {', '.join(info['maps'])}; agents {', '.join(info['agents'])}; seeds "
        f"{', '.join(map(str, info['seeds']))}; episodes {info['episodes']}; "
        f"{info['num_envs']} envs per run. {_timing(info)} on {info['cpus']} CPU(s) (train() "
        f"uses {info['num_threads']} torch thread(s)).",
        "",
        f"## Results (mean ± std over {n_seeds} seed(s))"
        if n_seeds > 1
        else "## Results (one seed)",
        "",
        "| " + " | ".join(head) + " |",
        "|" + "|".join("---" for _ in head) + "|",
    ]
    for r in rows:
        cells = [r["env"], r["agent"]]
        for key, _, spec in METRICS:
            cells.append(_fmt(r[f"{key}_mean"], r[f"{key}_std"], spec, r["n_seeds"]))
            if key in ("mean_steps", "optimality_ratio") and 0 < r[f"{key}_n"] < r["n_seeds"]:
                cells[-1] += f" ({r[f'{key}_n']}/{r['n_seeds']} seeds)"
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "## The report's claims, checked against these numbers", ""]
    by = {(r["env"], r["agent"]): r for r in rows}
    q35, h35 = by.get((REPORT_MAP, "q")), by.get((REPORT_MAP, "hybrid"))
    report_ratio = REPORT_SECONDS["q"] / REPORT_SECONDS["hybrid"]
    lines.append(
        f"The report ({REPORT_MAP}, {REPORT_EPISODES} episodes): plain Q-learning "
        f"{REPORT_SECONDS['q']} s vs hybrid {REPORT_SECONDS['hybrid']} s ({report_ratio:.2f}x "
        'faster), "both got the required result".'
    )
    lines.append("")
    if q35 and h35:
        ratio = q35["train_seconds_mean"] / max(h35["train_seconds_mean"], 1e-9)
        both = (
            q35["success_rate_mean"] >= REQUIRED_SUCCESS
            and h35["success_rate_mean"] >= REQUIRED_SUCCESS
        )
        lines.append(
            f"Here ({REPORT_MAP}, {q35['episodes']} episodes): plain Q-learning "
            f"{q35['train_seconds_mean']:.1f} s vs hybrid {h35['train_seconds_mean']:.1f} s: "
            + (
                f"the hybrid is {ratio:.2f}x faster"
                if ratio > 1
                else f"the hybrid is {1 / ratio:.2f}x slower"
            )
            + f" (report: {report_ratio:.2f}x faster); per env step: hybrid "
            f"{h35['steps_per_second_mean']:,.0f} vs q {q35['steps_per_second_mean']:,.0f} "
            f"steps/s, over {h35['env_steps_mean']:,.0f} vs {q35['env_steps_mean']:,.0f} env "
            "steps. Greedy success: q "
            f"{q35['success_rate_mean']:.0%}, hybrid {h35['success_rate_mean']:.0%}, so "
            f'"both got the required result" (success >= {REQUIRED_SUCCESS:.0%}) '
            + ("holds." if both else "does not hold.")
        )
    else:
        lines.append(f"{REPORT_MAP} with both q and hybrid is not in this comparison.")
    lines += [
        "",
        'Per map, is the hybrid better (lower mean) than plain Q-learning? "holds": lower and '
        'the mean ± std intervals do not overlap; "(spreads overlap)": the means differ but '
        "not by more than the two spreads together.",
        "",
        "| env | hybrid faster (wall time) | fewer episodes to greedy success >= 90% | "
        "fewer episodes to settle: return | fewer episodes to settle: steps | "
        "flatter Q-change (settles sooner) |",
        "|---|---|---|---|---|---|",
    ]
    for c in checks:
        lines.append(
            f"| {c['env']} | {c['faster']}: {c['faster_numbers']} s (q/hybrid "
            f"{c['time_ratio']:.2f}x) | {c['greedy_sooner']}: {c['greedy_sooner_numbers']} | "
            f"{c['settle_return']}: {c['settle_return_numbers']} | "
            f"{c['settle_steps']}: {c['settle_steps_numbers']} | {c['q_flatter']}: "
            f"{c['q_flatter_numbers']} |"
        )
    if not checks:
        lines.append("| (no map with both q and hybrid) | | | | | |")
    lines += [
        "",
        "## Notes",
        "",
        "- *train s*: `train_seconds` of eval.json, the training loop's wall time (not the "
        "greedy evaluation). *env steps*: ticks summed over all envs. Both agents run the same "
        "number of episodes, so an agent whose episodes end early (collisions) takes fewer steps.",
        "- *return settles @ ep* (and *steps*): the number of episodes completed (in completion "
        "order, all envs together) when the trailing moving average over w = min(200, N // 10) "
        "episodes enters the band [f - tol, f + tol] and never leaves it; f: the mean of the "
        "last max(w, N // 10) episodes (the tail); tol = max(5% of the moving average's range "
        "over the run, 4 x std(tail) / sqrt(w), i.e. 4 standard errors of a w-episode mean). "
        "The earliest possible value is w. Returns are in each agent's own reward "
        "units (q: `unit_safe`, hybrid: `shaped` by default), so compare episodes, not returns.",
        f"- *greedy success >= {GREEDY_LEVEL:.0%} from ep*: the episodes completed at the first "
        f"periodic greedy evaluation (every {COMPARE_EVAL_EVERY} episodes, "
        "`periodic_eval_episodes` each) from which greedy success stays at or above "
        f"{GREEDY_LEVEL:.0%} through the final evaluation; the run's episode count when it "
        "never does. The measure of learning speed that does not depend on the reward units.",
        "- *Q-change settles @ ep*: the first logging point (every "
        f"{info['log_every']} episodes) after which `train/q_delta` (mean |Q_now - Q_before| over "
        f"the table) stays at or below {Q_SETTLE_FRACTION:.0%} of its peak; the run's last "
        "logging point (its episode count) when it never does. A curve that is zero "
        "throughout (a table that never changes) settles at the first point. "
        "*Q-change tail/peak*: the mean q_delta of the "
        f"last {Q_TAIL_FRACTION:.0%} of logging points over its peak (0: flat; scale-free, "
        "because the reward schemes and table sizes differ).",
        "- *greedy success / collision*, *mean steps* (successful episodes), *optimal steps* "
        "(BFS, or the (cell, time) search for maps with movers) and *steps / optimal*: the "
        "greedy evaluation after training (eval.json; "
        f"{info['eval_episodes']} episodes). n/a: no successful episode.",
        "- Spread: the sample standard deviation over seeds (none with one seed). "
        "Per-run numbers: runs.csv; run folders: MAP/AGENT/seedS/.",
    ]
    return "\n".join(lines) + "\n"


def _band(curves: list[np.ndarray]):
    n = min(len(c) for c in curves)
    arr = np.stack([c[:n] for c in curves])
    return arr.mean(0), arr.min(0), arr.max(0)


def plot_map(env: str, runs: list[dict], out: Path) -> Path:
    """Both agents' moving-average return, steps and success share over episodes (seed band).

    Returns under different reward schemes are in different units: each agent then gets its own
    return panel (never twin axes, which would invite comparing the two scales)."""
    agents = list(dict.fromkeys(r["agent"] for r in runs if r["env"] == env))
    rewards = {r["agent"]: r["reward"] for r in runs if r["env"] == env}
    twin = len(set(rewards.values())) > 1  # one return panel per agent
    n_ret = len(agents) if twin else 1
    fig = new_figure((8.0, 9.0 + 2.4 * (n_ret - 1)))
    axes = fig.subplots(n_ret + 2, 1, sharex=True)
    ret_axes = {agent: axes[k if twin else 0] for k, agent in enumerate(agents)}
    steps_ax, success_ax = axes[n_ret], axes[n_ret + 1]
    for agent in agents:
        colour = AGENT_COLOURS.get(agent, f"C{agents.index(agent)}")
        rs = [r for r in runs if r["env"] == env and r["agent"] == agent]
        eps = [read_episodes(Path(r["run_dir"]) / EPISODES_CSV) for r in rs]
        n = min(len(e["return"]) for e in eps)
        w = ma_window(n)
        x = np.arange(w, n + 1)
        label = f"{agent} ({len(rs)} seed{'s' if len(rs) > 1 else ''})"
        for ax, series in (
            (ret_axes[agent], [moving_average(e["return"][:n], w) for e in eps]),
            (steps_ax, [moving_average(e["steps"][:n], w) for e in eps]),
            (
                success_ax,
                [100 * moving_average(np.asarray(e["outcome"][:n]) == "success", w) for e in eps],
            ),
        ):
            mean, lo, hi = _band(series)
            ax.plot(x[: len(mean)], mean, color=colour, linewidth=1.6, label=label)
            if len(rs) > 1:
                ax.fill_between(x[: len(mean)], lo, hi, color=colour, alpha=0.2, linewidth=0)
        if twin:
            ret_axes[agent].set_ylabel(
                f"{agent} return ({rewards[agent]} reward units)", color=colour
            )
    if not twin:
        axes[0].set_ylabel(f"return ({next(iter(rewards.values()))} reward units)")
    for ax in dict.fromkeys(ret_axes.values()):
        ax.legend(loc="lower right", fontsize=8)
    several = any(sum(r["env"] == env and r["agent"] == a for r in runs) > 1 for a in agents)
    axes[0].set_title(
        f"{env}: moving averages over {w} episodes" + (", band: seeds' min-max" if several else ""),
        fontsize=11,
    )
    steps_ax.set_ylabel("steps per episode (ticks)")
    success_ax.set_ylabel("success share (%)")
    success_ax.set_ylim(0, 100)
    success_ax.set_xlabel("episode (completed, across all envs)")
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    save_figure(fig, out)
    return out


def write_comparison(run_dirs: Sequence[Path], out: Path, info: dict | None = None) -> dict:
    """Table, Markdown and per-map PNGs from finished run folders; returns the written paths."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    runs = [run_metrics(d) for d in run_dirs]
    rows = aggregate(runs)
    checks = claims(rows)
    first = load_checkpoint(run_dirs[0])["config"] if run_dirs else {}
    info = {
        "maps": list(dict.fromkeys(r["env"] for r in runs)),
        "agents": list(dict.fromkeys(r["agent"] for r in runs)),
        "seeds": list(dict.fromkeys(r["seed"] for r in runs)),
        "episodes": ", ".join(str(e) for e in dict.fromkeys(r["episodes"] for r in runs)),
        "num_envs": ", ".join(str(e) for e in dict.fromkeys(r["num_envs"] for r in runs)),
        "wall_seconds": None,  # known to compare() only, which times the whole grid
        "train_seconds": sum(r["train_seconds"] for r in runs),
        "cpus": os.cpu_count(),
        "num_threads": first.get("num_threads", "?"),
        "log_every": first.get("log_every", "?"),
        "eval_episodes": first.get("eval_episodes", "?"),
        **(info or {}),
    }
    paths = {
        "csv": write_csv(out / "comparison.csv", rows),
        "runs_csv": write_csv(out / "runs.csv", runs),
    }
    md = out / "comparison.md"
    md.write_text(markdown(rows, checks, info))
    paths["md"] = md
    paths["plots"] = [plot_map(env, runs, out / f"compare_{env}.png") for env in info["maps"]]
    return paths


# ---------------------------------------------------------------------------------------------
# Running the grid


def run_folder(out: Path, env: str, agent: str, seed: int) -> Path:
    return Path(out) / env / agent / f"seed{seed}"


def overrides_for(
    env: str, agent: str, seed: int, episodes: int | None, num_envs: int | None, extra=()
) -> list[str]:
    ov = [
        f"env={env}", f"agent={agent}", f"seed={seed}", "progress_bar=false",
        f"eval_every={COMPARE_EVAL_EVERY}", *COMPARE_RUNS,
    ]  # fmt: skip
    if episodes is not None:
        ov.append(f"agent.episodes={episodes}")
    if num_envs is not None:
        ov.append(f"num_envs={num_envs}")
    return ov + list(extra)


def _reusable(run_dir: Path, cfg) -> bool:
    """A finished run in `run_dir` with the same config (for --reuse)."""
    from hybridq.config.schema import plain_config

    if not (run_dir / EVAL_JSON).is_file():
        return False
    try:
        saved = load_checkpoint(run_dir)["config"]
    except CheckpointError:
        return False
    return saved == plain_config(cfg)


def check_names(maps: Sequence[str], agents: Sequence[str]) -> None:
    from hybridq.conf import CONF_DIR  # the configs installed with the package

    for group, names in (("env", maps), ("agent", agents)):
        known = sorted(p.stem for p in (CONF_DIR / group).glob("*.yaml"))
        if not names:
            raise CompareError(f"no {group} given")
        for name in names:
            if name not in known:
                raise CompareError(f"unknown {group} {name!r} (known: {', '.join(known)})")


def compare(
    maps: Sequence[str] = DEFAULT_MAPS,
    agents: Sequence[str] = DEFAULT_AGENTS,
    seeds: Sequence[int] = DEFAULT_SEEDS,
    *,
    out: Path,
    episodes: int | None = None,
    num_envs: int | None = None,
    overrides: Sequence[str] = (),
    reuse: bool = False,
    log: Callable[[str], None] | None = print,
) -> dict:
    """Train every map x agent x seed into `out`, then `write_comparison`; returns its paths."""
    from hybridq.config.schema import compose_config
    from hybridq.train import train

    check_names(maps, agents)
    if not seeds:
        raise CompareError("no seeds given")
    log = log or (lambda _msg: None)
    out = Path(out)
    grid = [(m, a, s) for m in maps for a in agents for s in seeds]
    run_dirs = []
    t0 = time.perf_counter()
    for k, (env, agent, seed) in enumerate(grid, start=1):
        cfg = compose_config(overrides_for(env, agent, seed, episodes, num_envs, overrides))
        run_dir = run_folder(out, env, agent, seed)
        tag = f"[{k:>{len(str(len(grid)))}}/{len(grid)}] {env} {agent} seed {seed}"
        if reuse and _reusable(run_dir, cfg):
            result = json.loads((run_dir / EVAL_JSON).read_text())
            note = "reused"
        else:
            t = time.perf_counter()
            result = train(cfg, run_dir)
            note = f"{time.perf_counter() - t:.1f} s with eval"
        run_dirs.append(run_dir)
        log(
            f"{tag}: trained {result['train_seconds']:.1f} s ({note}), "
            f"{result['env_steps']:,} env steps, greedy success {result['success_rate']:.0%}, "
            f"collision {result['collision_rate']:.0%}  [elapsed {time.perf_counter() - t0:.0f} s]"
        )
    wall = time.perf_counter() - t0
    paths = write_comparison(
        run_dirs,
        out,
        {"maps": list(maps), "agents": list(agents), "seeds": list(seeds), "wall_seconds": wall},
    )
    log(f"wrote {paths['md']} and {paths['csv']} ({wall:.0f} s for {len(grid)} runs)")
    return paths


def _list(text: str, kind: Callable = str) -> list:
    try:
        return [kind(t.strip()) for t in text.split(",") if t.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a comma-separated list: {text!r}") from None


def deep_argv(argv: Sequence[str]) -> list[str] | None:
    """`hybridq-baseline`'s arguments for `hybridq-compare --deep ALGOS ...` (`--deep` becomes
    `--algos`), or None without `--deep`."""
    deep = [a == "--deep" or a.startswith("--deep=") for a in argv]
    if not any(deep):
        return None
    return ["--algos" + a[len("--deep") :] if d else a for a, d in zip(argv, deep, strict=True)]


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    deep = deep_argv(argv)
    if deep is not None:  # the deep-RL baselines beside the hybrid: hybridq.baseline
        from hybridq.baseline import main as baseline_main

        return baseline_main(deep, prog="hybridq-compare --deep")
    parser = argparse.ArgumentParser(
        prog="python -m hybridq.compare",
        description=(
            "Train every map x agent x seed (each in OUT/MAP/AGENT/seedS), then write "
            "OUT/comparison.md, comparison.csv, runs.csv and compare_MAP.png: wall time, env "
            "steps, episodes until return/steps/Q-change settle, greedy success/collision and "
            "steps vs optimal, mean and std over seeds, with the report's claims checked. "
            "Defaults take under a minute on 2 cores."
        ),
    )
    parser.add_argument("--maps", type=_list, default=list(DEFAULT_MAPS), help="env configs")
    parser.add_argument("--agents", type=_list, default=list(DEFAULT_AGENTS), help="agents")
    parser.add_argument(
        "--seeds", type=lambda t: _list(t, int), default=list(DEFAULT_SEEDS), help="seeds"
    )
    parser.add_argument(
        "--episodes", type=int, default=None, help="episodes per run (default: each config's)"
    )
    parser.add_argument("--num-envs", type=int, default=None, help="envs per run (default 256)")
    parser.add_argument(
        "--out", type=Path, default=None,
        help="output folder (default outputs/compare/DATE/TIME)",
    )  # fmt: skip
    parser.add_argument(
        "--reuse", action="store_true",
        help="skip runs whose folder already holds a finished run with the same config",
    )  # fmt: skip
    parser.add_argument(
        "overrides", nargs="*", help="extra Hydra overrides for every run, e.g. eval_episodes=100"
    )
    parser.add_argument(
        "--deep", metavar="ALGOS",
        help="ppo,dqn: the deep-RL baselines beside the hybrid instead (hybridq-baseline, whose "
        "options follow: hybridq-baseline --help)",
    )  # fmt: skip
    args = parser.parse_args(argv)
    if args.episodes is not None and args.episodes < 1:
        parser.error("--episodes must be >= 1")
    if args.num_envs is not None and args.num_envs < 1:
        parser.error("--num-envs must be >= 1")
    out = args.out or Path("outputs/compare") / datetime.now().strftime("%Y-%m-%d/%H-%M-%S")
    try:
        paths = compare(
            args.maps, args.agents, args.seeds, out=out, episodes=args.episodes,
            num_envs=args.num_envs, overrides=args.overrides, reuse=args.reuse,
        )  # fmt: skip
    except CompareError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # config composition/validation errors from Hydra or train()
        from hybridq.train import user_errors

        if isinstance(exc, user_errors()) or type(exc).__module__.startswith(
            ("hydra", "omegaconf")
        ):
            print(f"error: {str(exc).splitlines()[0]}", file=sys.stderr)
            return 2
        raise
    print(paths["md"].read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
