"""Benchmark: `python -m hybridq.bench [--json] [--quick] [--baseline-python PATH] [options]`.

The figures a user feels, each from `python -m hybridq.train` run as a subprocess:
- the wall time of a default `static35` run (progress bar off);
- the throughput (env-steps/s and episodes/s of the training loop, from its `eval.json`) of a
  long run, by default two million episodes of `generated` at 2048 envs (`--long-run`);
- the first run after the compiled kernels' cache is cleared (the default static35 run with an
  empty `NUMBA_CACHE_DIR`): its compile time is its wall time minus a warm run's.
With `--baseline-python` (another checkout's interpreter) those runs alternate between that
interpreter and this one for `--repeats` rounds, and each figure's ratio new / baseline is the
median of its rounds' ratios: old and new code on one machine at the same moments.

In this process, unless `--runs-only`:
- per env, at batch sizes B and torch thread counts T: env-only steps/s (`World.step` with
  pre-drawn random actions) and full training steps/s (`TrainLoop.tick`: act, step, rewards, Q
  update, resets), against the plain-Python per-env reference (`hybridq.learning.reference`);
- at B = 1024 and 4096, the full tick against its floor (`hybridq.tick_floor`, a compiled loop
  of only the work no tick can skip, timed in turn with the tick);
- 2 threads against 1, also with another process holding a core (a busy-loop child);
- start-up (`python -m hybridq.train --help`, `import torch` alone), greedy evaluation with and
  without the loop cut, the Q-tables' bytes and the peak resident memory.

In-process rates are wall-clock: each is the best of a few short timing windows, which keeps
bursts of load from other processes out of the number; the load average is printed with them.
`--soak ...` hands the remaining arguments to `hybridq.soak.main` (the soak test).
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import os
import platform
import random
import resource
import shlex
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Collection, Sequence
from pathlib import Path

import numpy as np
import torch

from hybridq.config.build import build, build_world
from hybridq.config.schema import compose_config
from hybridq.learning.reference import RefBatch, ref_config
from hybridq.tick_floor import FLOOR_TABLE_BYTES, floor_ticks
from hybridq.world.env_configs import scenario_from_env_config

SHIPPED_ENVS = (
    "static8",
    "static35",
    "dynamic5x16",
    "dynamic35",
    "corridor20",
    "dynamic35_walkers",
    "hospital",
)
DEFAULT_AGENT = {"corridor20": "regions"}  # the rest: hybrid
BATCH_SIZES = (1, 64, 256, 1024, 4096)
THREADS = (1, 2)
EPSILON = 0.2  # a mid-schedule epsilon for the full tick (the cost barely depends on it)
REF_ENVS = 32  # reference envs per tick (the joint update needs a batch, as in training)
FLOOR_BATCH_SIZES = (1024, 4096)  # the tick timed against its floor (`tick_floor`) at these B

DEFAULT_RUN = ("env=static35",)  # figure (a) and, with an empty kernel cache, (c)
WARM_RUN = ("env=static35", "agent.episodes=1000", "plots=false")  # fills the caches, untimed
LONG_RUN = "env=generated num_envs=2048 eval_every=0"  # figure (b): a long run, as transfer's
LONG_EPISODES = 2_000_000
QUICK_EPISODES = 1000
# targets for new / baseline (docs/performance.md; seconds: at most, rates: at least)
TARGETS = {
    "default_run_seconds": ("<=", 1.05),
    "long_run_env_steps_per_s": (">=", 1 / 1.05),
    "long_run_episodes_per_s": (">=", 1 / 1.05),
    "first_run_compile_seconds": ("<=", 0.6),
}
FIGURE_LABELS = {
    "default_run_seconds": "default static35 run, wall s",
    "first_run_compile_seconds": "first run's compile time, s",
    "first_run_seconds": "first run (empty kernel cache), wall s",
    "long_run_env_steps_per_s": "long run, env-steps/s",
    "long_run_episodes_per_s": "long run, episodes/s",
    "long_run_seconds": "long run, wall s",
}


# ------------------------------------------------------------------------------------------------
# machine


def _numba_version() -> str:
    try:
        import numba
    except ImportError:
        return "not installed"
    return numba.__version__


def load_average() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def machine_info() -> dict:
    model, physical = platform.processor() or "unknown", None
    try:
        text = Path("/proc/cpuinfo").read_text()
        for line in text.splitlines():
            key, _, value = line.partition(":")
            key, value = key.strip(), value.strip()
            if key == "model name" and model in ("unknown", "", platform.processor()):
                model = value
            elif key == "cpu cores" and physical is None:
                physical = int(value)
    except OSError:
        pass
    return {
        "cpu": model,
        "cores": physical or os.cpu_count(),
        "logical_cpus": os.cpu_count(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "numpy": np.__version__,
        "numba": _numba_version(),
        "platform": platform.platform(),
        "load_average": load_average(),
    }


# ------------------------------------------------------------------------------------------------
# in-process timing


def _window(fn: Callable[[], int], seconds: float) -> tuple[float, float]:
    """Units per wall second of `fn` run for about `seconds`, and CPU seconds per wall second."""
    units, t0, c0 = 0, time.perf_counter(), time.process_time()
    while True:
        units += fn()
        dt = time.perf_counter() - t0
        if dt >= seconds:
            break
    return units / dt, (time.process_time() - c0) / dt


def _warm_up(fn: Callable[[], int], seconds: float) -> None:
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < min(seconds, 0.1):  # caches, allocator, pools
        fn()


def _rates(rates: list[float], cpu: list[float]) -> dict:
    return {
        "best": max(rates),
        "median": float(np.median(rates)),
        "cpu_per_wall": float(np.median(cpu)),
    }


def best_rate(fn: Callable[[], int], seconds: float, repeats: int) -> dict:
    """Run `fn` (returns work units done) in `repeats` windows of about `seconds` each.

    Returns the best and median units per wall second, and CPU seconds per wall second (1.0
    per busy thread; lower means the process waited for a CPU).
    """
    _warm_up(fn, seconds)
    windows = [_window(fn, seconds) for _ in range(repeats)]
    return _rates([w[0] for w in windows], [w[1] for w in windows])


def interleaved_rates(
    fns: dict[str, Callable[[], int]],
    threads: Sequence[int],
    seconds: float,
    repeats: int,
    one_thread: Collection[str] = (),
) -> dict[tuple[str, int], dict]:
    """`best_rate` of each fn at each thread count, their windows taken in turn (fn 1 on 1
    thread, fn 1 on 2 threads, fn 2 ..., then again): what else runs on the machine then
    weighs on every setting alike, and the ratios between them compare like with like. The fns
    named in `one_thread` run one thread whatever the setting: one window a round, under
    key `(name, 1)`."""
    windows: dict[tuple[str, int], list[tuple[float, float]]] = {}
    for t in threads:
        torch.set_num_threads(t)
        for fn in fns.values():
            _warm_up(fn, seconds)
    for _ in range(repeats):
        for key, fn in fns.items():
            for t in (1,) if key in one_thread else threads:
                torch.set_num_threads(t)
                windows.setdefault((key, t), []).append(_window(fn, seconds))
    return {k: _rates([w[0] for w in v], [w[1] for w in v]) for k, v in windows.items()}


def _config(env: str, agent: str, num_envs: int):
    return compose_config([f"env={env}", f"agent={agent}", f"num_envs={num_envs}"])


def env_only_tick(env: str, agent: str, num_envs: int, ticks: int) -> Callable[[], int]:
    """`ticks` world steps per call with random actions drawn up front."""
    cfg = _config(env, agent, num_envs)
    world = build_world(cfg, scenario_from_env_config(cfg.env), num_envs, 0, None)
    world.reset()
    g = torch.Generator().manual_seed(0)
    actions = [torch.randint(0, world.num_actions, (num_envs,), generator=g) for _ in range(64)]
    k = [0]

    def run() -> int:
        for _ in range(ticks):
            world.step(actions[k[0] % 64])
            k[0] += 1
        return ticks

    return run


def train_tick(env: str, agent: str, num_envs: int, ticks: int) -> tuple[Callable[[], int], int]:
    """`ticks` full training ticks per call (`TrainLoop.tick`, the default backend); also
    returns the Q-table bytes."""
    from hybridq.learning.loop import TrainLoop

    cfg = _config(env, agent, num_envs)
    parts = build(cfg)
    loop = TrainLoop(cfg, parts)

    def run() -> int:
        for _ in range(ticks):
            loop.tick(EPSILON)
        return ticks

    return run, parts.table.nbytes


def reference_ticks(env: str, agent: str, full: bool) -> Callable[[], int]:
    """Reference env-steps per call: `REF_ENVS` envs, one tick (full) or one step each."""
    cfg = _config(env, agent, REF_ENVS)
    ref = RefBatch.build(scenario_from_env_config(cfg.env), REF_ENVS, ref_config(cfg))
    rnd = random.Random(0)
    movers = ref.num_movers
    num_actions = ref.envs[0].num_actions

    def phases(n: int) -> list[list[tuple[float, float]]]:
        return [[(rnd.random(), rnd.random()) for _ in range(movers)] for _ in range(n)]

    ref.reset(phases)
    if full:

        def run() -> int:
            draws = [(rnd.random(), rnd.randrange(num_actions)) for _ in range(REF_ENVS)]
            ref.tick(EPSILON, draws, phases)
            return REF_ENVS

        return run

    def run_env() -> int:
        ref.step([rnd.randrange(num_actions) for _ in range(REF_ENVS)], phases)
        return REF_ENVS

    return run_env


SB3_ENVS = 1024  # the adapter's rate is taken at this many envs (issue 37's target: >= 1M/s)
PPO_ENVS, PPO_STEPS = 64, 16384  # PPO's fps on the adapter and on a DummyVecEnv


def sb3_figures(seconds: float, repeats: int) -> dict:
    """SB3's `VecEnv.step` on the adapter (`hybridq.sb3`, dynamic35) with random actions
    against `World.step` alone at `SB3_ENVS` envs, their windows in turn; then PPO's total fps
    (`MlpPolicy`, `PPO_STEPS` steps) on the adapter and on SB3's `DummyVecEnv` of single-robot
    Gymnasium envs, `PPO_ENVS` envs each, and whether the adapter's PPO run logged a success
    rate. Empty without stable-baselines3 (extra `sb3`)."""
    try:
        import gymnasium  # noqa: F401
        from stable_baselines3 import PPO
        from stable_baselines3.common.env_util import make_vec_env as sb3_make_vec_env

        import hybridq.gym  # noqa: F401  (registers the ids)
        import hybridq.sb3
    except ImportError:
        return {}
    venv = hybridq.sb3.make_vec_env("dynamic35", SB3_ENVS, seed=0)
    venv.reset()
    rng = np.random.default_rng(0)
    actions = rng.integers(0, venv.action_space.n, (64, SB3_ENVS))
    ticks = 16

    def adapter() -> int:
        for k in range(ticks):
            venv.step(actions[k % 64])
        return ticks * SB3_ENVS

    world_only = env_only_tick("dynamic35", "q", SB3_ENVS, ticks)
    fns = {"adapter": adapter, "world": lambda: world_only() * SB3_ENVS}
    rates = interleaved_rates(fns, [1], seconds, repeats)
    venv.close()

    def ppo(make) -> tuple[float, bool]:
        model = PPO("MlpPolicy", make(), n_steps=128, batch_size=1024, seed=0, device="cpu")
        t0 = time.perf_counter()
        model.learn(PPO_STEPS)
        fps = model.num_timesteps / (time.perf_counter() - t0)
        return fps, len(model.ep_success_buffer) > 0  # SB3 logs rollout/success_rate from it

    adapter_fps, logged = ppo(lambda: hybridq.sb3.make_vec_env("dynamic35", PPO_ENVS, seed=0))
    dummy_fps, _ = ppo(lambda: sb3_make_vec_env("hybridq/Dynamic35-v0", PPO_ENVS, seed=0))
    return {
        "num_envs": SB3_ENVS,
        "adapter_steps_per_s": rates[("adapter", 1)]["best"],
        "world_steps_per_s": rates[("world", 1)]["best"],
        "ppo_envs": PPO_ENVS,
        "ppo_steps": PPO_STEPS,
        "ppo_fps_adapter": adapter_fps,
        "ppo_fps_dummy_vec_env": dummy_fps,
        "ppo_logged_success_rate": logged,
    }


def _busy_child() -> subprocess.Popen:
    """A process that keeps one core busy (a Python busy loop) until it is killed."""
    return subprocess.Popen([sys.executable, "-c", "while True: pass"])


def threads_under_load(env: str, agent: str, num_envs: int, seconds: float, repeats: int) -> dict:
    """Full training tick with 1 and 2 threads while another process holds a core."""
    fn, _ = train_tick(env, agent, num_envs, max(1, 4096 // num_envs))
    child = _busy_child()
    try:
        time.sleep(0.2)  # let it start
        rates = {}
        for t in (1, 2, 1, 2):  # twice each, alternating: the best of each
            torch.set_num_threads(t)
            r = best_rate(fn, seconds, repeats)["best"] * num_envs
            rates[t] = max(rates.get(t, 0.0), r)
    finally:
        child.kill()
        child.wait()
    return {
        "env": env,
        "agent": agent,
        "num_envs": num_envs,
        "steps_per_s_1": rates[1],
        "steps_per_s_2": rates[2],
        "two_vs_one": rates[2] / rates[1],
    }


def eval_times() -> dict:
    """Greedy evaluation (`eval_episodes`) with and without the loop cut, compiled
    (`backend=fused`) and tick by tick on tensors (`backend=torch`), on dynamic35 with agent q
    and a table that waits (the policy never reaches the goal). Each after a first evaluation
    that builds the parts (kept between evaluations, as training's periodic ones)."""
    from hybridq.evaluate import evaluate

    out: dict = {"env": "dynamic35", "agent": "q"}
    for backend in ("fused", "torch"):
        cfg = compose_config(["env=dynamic35", "agent=q", f"backend={backend}"])
        table = build(cfg).table
        table.values[:, 4] = 1.0  # relative5 action 4: wait
        out["episodes"] = int(cfg.eval_episodes)
        evaluate(cfg, table)  # builds the evaluation's parts (and loads the kernels)
        for cut in (True, False):
            t0 = time.perf_counter()
            ev = evaluate(cfg, table, cut_loops=cut)
            out[f"{backend}_seconds_{'cut' if cut else 'uncut'}"] = time.perf_counter() - t0
            if cut:
                out["cut_episodes"] = ev["cut_episodes"]
    return out


# ------------------------------------------------------------------------------------------------
# subprocess figures


class RunFailed(RuntimeError):
    """A timed subprocess exited with an error."""


def _child_env(numba_cache_dir: Path | None = None) -> dict[str, str]:
    # bytecode caching on, as for a user (some sandboxes set PYTHONDONTWRITEBYTECODE, and every
    # run would compile hybridq's modules again); no PYTHONPATH, so each interpreter imports
    # its own checkout
    drop = {"PYTHONDONTWRITEBYTECODE", "PYTHONPATH", "NUMBA_CACHE_DIR"}
    env = {k: v for k, v in os.environ.items() if k not in drop}
    if numba_cache_dir is not None:
        env["NUMBA_CACHE_DIR"] = str(numba_cache_dir)
    return env


def timed_process(argv: Sequence[str], cwd: Path, env: dict[str, str] | None = None) -> float:
    """Wall seconds of one process; `RunFailed` (with its last stderr line) if it fails."""
    t0 = time.perf_counter()
    proc = subprocess.run(
        argv, cwd=cwd, env=env or _child_env(), stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        tail = (proc.stderr.strip().splitlines() or ["(no output)"])[-1]
        raise RunFailed(f"{shlex.join(argv)} exited with {proc.returncode}: {tail}")
    return wall


def train_run(python: str, overrides: Sequence[str], cold_kernels: bool = False) -> dict:
    """`python -m hybridq.train` (progress bar off, a temporary run folder and working
    directory, so `python` imports its own installed hybridq): the process's wall seconds and
    the run's `eval.json` figures. `cold_kernels`: with an empty `NUMBA_CACHE_DIR`, so every
    kernel the run uses is compiled (as the first run after `make clean-kernels`)."""
    with tempfile.TemporaryDirectory(prefix="hybridq-bench-") as tmp:
        tmp_path = Path(tmp)
        run_dir = tmp_path / "run"
        argv = [
            python, "-m", "hybridq.train", "progress_bar=false", *overrides,
            f"hydra.run.dir={run_dir}",
        ]  # fmt: skip
        cache = tmp_path / "numba-cache" if cold_kernels else None
        wall = timed_process(argv, tmp_path, _child_env(cache))
        ev = json.loads((run_dir / "eval.json").read_text())
    train_s = float(ev["train_seconds"])
    return {
        "wall_seconds": wall,
        "train_seconds": train_s,
        "episodes": int(ev["episodes"]),
        "env_steps": int(ev["env_steps"]),
        "env_steps_per_s": ev["env_steps"] / train_s if train_s > 0 else math.nan,
        "episodes_per_s": ev["episodes"] / train_s if train_s > 0 else math.nan,
    }


def run_plan(
    episodes: int | None, long_run: Sequence[str], long_episodes: int, cold: bool
) -> dict[str, list[str] | None]:
    """The subprocess runs of one round, by figure: their train overrides (None: not run).
    `episodes`: of the static35 runs (None: the config's; 0: none)."""
    default = [*DEFAULT_RUN] + ([f"agent.episodes={episodes}"] if episodes else [])
    return {
        "default": default if episodes != 0 else None,
        "first": default if episodes != 0 and cold else None,
        "long": [*long_run, f"agent.episodes={long_episodes}"] if long_episodes > 0 else None,
    }


def round_figures(runs: dict[str, dict]) -> dict[str, float]:
    """The figures of one interpreter's runs of one round (`runs`: by plan key)."""
    out = {}
    if "default" in runs:
        out["default_run_seconds"] = runs["default"]["wall_seconds"]
    if "first" in runs:
        out["first_run_seconds"] = runs["first"]["wall_seconds"]
        out["first_run_compile_seconds"] = runs["first"]["wall_seconds"] - out.get(
            "default_run_seconds", math.nan
        )
    if "long" in runs:
        out["long_run_env_steps_per_s"] = runs["long"]["env_steps_per_s"]
        out["long_run_episodes_per_s"] = runs["long"]["episodes_per_s"]
        out["long_run_seconds"] = runs["long"]["wall_seconds"]
    return out


def train_figures(
    pythons: dict[str, str],
    plan: dict[str, list[str] | None],
    rounds: int,
    run: Callable[[str, Sequence[str], bool], dict] = train_run,
    progress: bool = False,
) -> dict:
    """Each planned run with each interpreter (`pythons`: name -> path) in turn, `rounds`
    times, the order of the interpreters reversed every other round (so a drift of the
    machine's load weighs on both alike). Before the rounds, one short untimed run per
    interpreter (`WARM_RUN`) fills its bytecode and kernel caches. With two interpreters,
    `ratios` holds each figure's median over the rounds of second / first (new / baseline),
    `best_ratios` the ratio of each one's best round (least disturbed by other load)."""
    names = list(pythons)
    for name in names:
        run(pythons[name], WARM_RUN, False)
    samples: dict[str, list[dict[str, float]]] = {name: [] for name in names}
    for r in range(rounds):
        order = names if r % 2 == 0 else names[::-1]
        runs: dict[str, dict[str, dict]] = {name: {} for name in names}
        for key, overrides in plan.items():
            if overrides is None:
                continue
            for name in order:
                runs[name][key] = run(pythons[name], overrides, key == "first")
                if progress:
                    got = runs[name][key]
                    rate = f", {_si(got['env_steps_per_s'])} env-steps/s" if key == "long" else ""
                    print(
                        f"  round {r + 1} {key} {name}: wall {got['wall_seconds']:.2f} s{rate}",
                        file=sys.stderr,
                        flush=True,
                    )
        for name in names:
            samples[name].append(round_figures(runs[name]))
    out: dict = {
        "pythons": dict(pythons),
        "rounds": rounds,
        "plan": {k: v for k, v in plan.items() if v is not None},
        "samples": samples,
        "median": {
            name: {f: float(np.median([s[f] for s in rows])) for f in rows[0]}
            for name, rows in samples.items()
            if rows
        },
    }
    out["best"] = {
        name: {f: (max if f.endswith("_per_s") else min)(s[f] for s in rows) for f in rows[0]}
        for name, rows in samples.items()
        if rows
    }
    if len(names) == 2 and rounds > 0:
        base, new = (samples[n] for n in names)
        out["ratios"] = {
            f: float(np.median([n[f] / b[f] for b, n in zip(base, new, strict=True)]))
            for f in base[0]
        }
        out["best_ratios"] = {
            f: out["best"][names[1]][f] / out["best"][names[0]][f] for f in base[0]
        }
    return out


def startup_times(repeats: int = 2) -> dict:
    """Process wall seconds (best of `repeats`, after one run that fills the bytecode cache)
    of `python -m hybridq.train --help` and of `import torch` alone (the floor)."""
    py = sys.executable
    cases = {
        "import_torch": [py, "-c", "import torch"],
        "train_help": [py, "-m", "hybridq.train", "--help"],
    }
    with tempfile.TemporaryDirectory(prefix="hybridq-bench-") as tmp:
        cwd = Path(tmp)
        timed_process(cases["train_help"], cwd)
        return {k: min(timed_process(v, cwd) for _ in range(repeats)) for k, v in cases.items()}


# ------------------------------------------------------------------------------------------------
# the benchmark


def tick_rows(args: argparse.Namespace, seconds: float, repeats: int) -> tuple[list, list, dict]:
    """The ticks against the reference (and the floor), per env and B; the reference rates;
    the Q-table bytes."""
    results, reference, memory = [], [], {}
    for env in args.envs:
        for agent in args.agents or [DEFAULT_AGENT.get(env, "hybrid")]:
            torch.set_num_threads(1)
            # the reference is cheap to time: more windows, so one slow window cannot skew it;
            # timed before and after the env's rows, the best of both (a reference timed in a
            # slow spell of this shared machine would lift every ratio of the env)
            ref_repeats = max(repeats, 5)
            ref_env_fn = reference_ticks(env, agent, full=False)
            ref_full_fn = reference_ticks(env, agent, full=True)
            ref_env = best_rate(ref_env_fn, seconds, ref_repeats)["best"]
            ref_full = best_rate(ref_full_fn, seconds, ref_repeats)["best"]
            rows = []
            for b in args.batch_sizes:
                ticks = max(1, min(200, 4096 // b))  # per call: calls stay ~0.1-10 ms
                full_fn, qbytes = train_tick(env, agent, b, ticks)
                memory[f"{env}/{agent}"] = qbytes
                fns = {"env": env_only_tick(env, agent, b, ticks), "train": full_fn}
                if b in FLOOR_BATCH_SIZES and 1 in args.threads:  # against the 1-thread tick
                    fns["floor"] = floor_ticks(b, ticks)
                measured = interleaved_rates(fns, args.threads, seconds, repeats, ("floor",))
                for t in args.threads:
                    e, f = measured["env", t], measured["train", t]
                    row = {
                        "env": env,
                        "agent": agent,
                        "num_envs": b,
                        "threads": t,
                        "env_steps_per_s": e["best"] * b,
                        "train_steps_per_s": f["best"] * b,
                        "train_steps_per_s_median": f["median"] * b,
                        "cpu_per_wall": f["cpu_per_wall"],
                    }
                    if "floor" in fns:  # one-thread work, timed once a round
                        row["floor_steps_per_s"] = measured["floor", 1]["best"] * b
                        row["train_vs_floor"] = row["floor_steps_per_s"] / row["train_steps_per_s"]
                    rows.append(row)
                    if args.progress:
                        print(
                            f"  {env} {agent} B={b} T={t}: {row['train_steps_per_s']:,.0f} "
                            "train env-steps/s",
                            file=sys.stderr,
                            flush=True,
                        )
            torch.set_num_threads(1)
            ref_env = max(ref_env, best_rate(ref_env_fn, seconds, ref_repeats)["best"])
            ref_full = max(ref_full, best_rate(ref_full_fn, seconds, ref_repeats)["best"])
            reference.append(
                {"env": env, "agent": agent, "env_only_steps_per_s": ref_env,
                 "train_steps_per_s": ref_full}
            )  # fmt: skip
            for row in rows:
                row["env_vs_reference"] = row["env_steps_per_s"] / ref_env
                row["train_vs_reference"] = row["train_steps_per_s"] / ref_full
            results += rows
    return results, reference, memory


def run(args: argparse.Namespace) -> dict:
    t_start = time.perf_counter()
    machine = machine_info()
    threads_before = torch.get_num_threads()
    seconds, repeats = (0.1, 2) if args.quick else (args.seconds, args.repeats)
    results, reference, memory, loaded, startup, evaluation = [], [], {}, None, {}, {}
    sb3: dict = {}
    if not args.runs_only:
        results, reference, memory = tick_rows(args, seconds, repeats)
        if args.load and 2 in args.threads and (os.cpu_count() or 1) > 1:
            env = "dynamic35" if "dynamic35" in args.envs else args.envs[0]
            agent = DEFAULT_AGENT.get(env, "hybrid")
            loaded = threads_under_load(env, agent, 4096, seconds, repeats)
        torch.set_num_threads(threads_before)
        startup = startup_times() if args.startup else {}
        evaluation = eval_times() if args.eval else {}
        sb3 = sb3_figures(seconds, repeats) if args.sb3 else {}
        torch.set_num_threads(threads_before)
    plan = run_plan(args.episodes, args.long_run, args.long_episodes, args.compile)
    pythons = {"new": sys.executable}
    if args.baseline_python:
        pythons = {"baseline": args.baseline_python, "new": sys.executable}
    runs = None
    if any(v is not None for v in plan.values()):
        load_start = load_average()
        rounds = args.repeats if args.baseline_python else 1
        runs = train_figures(pythons, plan, rounds, progress=args.progress)
        runs["load_average"] = {"start": load_start, "end": load_average()}
    machine["load_average_end"] = load_average()
    return {
        "machine": machine,
        "settings": {
            "envs": list(args.envs),
            "agents": args.agents or "default per env",
            "batch_sizes": list(args.batch_sizes),
            "threads": list(args.threads),
            "window_seconds": seconds,
            "windows": repeats,
            "epsilon": EPSILON,
            "reference_envs": REF_ENVS,
            "rate": "best window, wall clock",
        },
        "results": results,
        "reference": reference,
        "threads_under_load": loaded,
        "startup_seconds": startup,
        "evaluation": evaluation,
        "sb3": sb3,
        "train_runs": runs,
        "memory": {
            "q_table_bytes": memory,
            "peak_rss_bytes": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,
        },
        "seconds": time.perf_counter() - t_start,
    }


def _si(x: float) -> str:
    if not math.isfinite(x):
        return "n/a"
    for unit, div in (("G", 1e9), ("M", 1e6), ("k", 1e3)):
        if abs(x) >= div:
            return f"{x / div:.2f}{unit}"
    return f"{x:.0f}"


def _figure(name: str, value: float) -> str:
    return _si(value) + "/s" if name.endswith("_per_s") else f"{value:.2f} s"


def format_report(doc: dict) -> str:
    m = doc["machine"]
    lines = [
        f"machine: {m['cpu']}, {m['cores']} cores ({m['logical_cpus']} logical CPUs); "
        f"python {m['python']}, torch {m['torch']}, numpy {m['numpy']}, "
        f"numba {m.get('numba', 'n/a')}",
        f"load average {m['load_average'][0]:.2f} at start, "
        f"{m.get('load_average_end', [math.nan])[0]:.2f} at end",
    ]
    ew = _env_width(doc)
    if doc["results"]:
        lines += [
            f"rates: best of {doc['settings']['windows']} windows of "
            f"{doc['settings']['window_seconds']} s; train = the full training tick "
            "(TrainLoop.tick, backend fused); env = World.step alone",
            "",
            f"{'env':<{ew}}{'agent':<8}{'B':>6}{'T':>3}{'env steps/s':>13}{'train steps/s':>15}"
            f"{'ns/step':>9}{'x ref env':>11}{'x ref train':>12}",
        ]
        for r in doc["results"]:
            lines.append(
                f"{r['env']:<{ew}}{r['agent']:<8}{r['num_envs']:>6}{r['threads']:>3}"
                f"{_si(r['env_steps_per_s']):>13}{_si(r['train_steps_per_s']):>15}"
                f"{1e9 / r['train_steps_per_s']:>9.0f}"
                f"{r['env_vs_reference']:>10.1f}x{r['train_vs_reference']:>11.1f}x"
            )
        lines += _floor_lines(doc)
        lines += ["", "reference (plain Python, one env at a time; best of before and after):"]
        for r in doc["reference"]:
            lines.append(
                f"  {r['env']:<{ew}}{r['agent']:<8} env-only {_si(r['env_only_steps_per_s']):>8}/s"
                f"   full tick {_si(r['train_steps_per_s']):>8}/s"
            )
    lines += _threads_lines(doc)
    if doc.get("startup_seconds"):
        st = doc["startup_seconds"]
        lines += [
            "",
            f"start-up (process wall, best of 2): python -m hybridq.train --help "
            f"{st['train_help']:.2f} s; import torch alone {st['import_torch']:.2f} s",
        ]
    if doc.get("evaluation"):
        ev = doc["evaluation"]
        lines += [
            "",
            f"greedy evaluation, {ev['env']} {ev['agent']} waiting ({ev['episodes']} episodes that "
            f"time out; {ev['cut_episodes']} cut):",
        ]
        for backend, how in (("fused", "compiled"), ("torch", "tensor ops")):
            cut, uncut = ev[f"{backend}_seconds_cut"], ev[f"{backend}_seconds_uncut"]
            lines.append(
                f"  backend={backend} ({how}): {cut:.3f} s with the loop cut, {uncut:.3f} s run "
                f"to max_steps ({uncut / cut:.1f}x)"
            )
    if doc.get("sb3"):
        sb = doc["sb3"]
        lines += [
            "",
            f"SB3 (hybridq.sb3, dynamic35, random actions, {sb['num_envs']} envs): VecEnv.step "
            f"{_si(sb['adapter_steps_per_s'])} env steps/s, World.step alone "
            f"{_si(sb['world_steps_per_s'])}/s",
            f"  PPO MlpPolicy, {sb['ppo_envs']} envs, {sb['ppo_steps']} steps: "
            f"{sb['ppo_fps_adapter']:,.0f} fps on the adapter, {sb['ppo_fps_dummy_vec_env']:,.0f} "
            f"on a DummyVecEnv; rollout/success_rate logged: "
            f"{'yes' if sb['ppo_logged_success_rate'] else 'no'}",
        ]
    lines += _train_run_lines(doc)
    if doc["memory"]["q_table_bytes"]:
        lines += ["", "memory:"]
        for k, v in doc["memory"]["q_table_bytes"].items():
            lines.append(f"  Q-table {k}: {v / 2**20:.1f} MiB (update scratch: 2x that)")
        lines.append(
            f"  peak RSS of this process: {doc['memory']['peak_rss_bytes'] / 2**20:.0f} MiB"
        )
    lines.append(f"total bench time {doc['seconds']:.0f} s")
    return "\n".join(lines)


def _env_width(doc: dict) -> int:
    """The env column's width: the longest env name of the report and a space (at least 12)."""
    names = [r["env"] for r in doc["results"] + doc.get("reference", [])]
    return max([12] + [len(n) + 1 for n in names])


def _floor_lines(doc: dict) -> list[str]:
    rows = [r for r in doc["results"] if r["threads"] == 1 and "train_vs_floor" in r]
    if not rows:
        return []
    lines = [
        "",
        f"the full tick (1 thread) against its floor (hybridq/tick_floor.py: per env two random "
        f"{FLOOR_TABLE_BYTES // 2**20} MiB-table row reads, one write, six mover updates; "
        "timed in turn with the tick):",
    ]
    ew = _env_width(doc)
    for r in rows:
        lines.append(
            f"  {r['env']:<{ew}}{r['agent']:<8} B={r['num_envs']:<5} tick "
            f"{1e9 / r['train_steps_per_s']:.0f} ns/env-step, floor "
            f"{1e9 / r['floor_steps_per_s']:.0f} ns: {r['train_vs_floor']:.2f}x the floor"
        )
    return lines


def _thread_pairs(doc: dict) -> list[tuple[str, int, float]]:
    one = {(r["env"], r["agent"], r["num_envs"]): r for r in doc["results"] if r["threads"] == 1}
    return [
        (r["env"], r["num_envs"], r["train_steps_per_s"] / base["train_steps_per_s"])
        for r in doc["results"]
        if r["threads"] == 2 and (base := one.get((r["env"], r["agent"], r["num_envs"])))
    ]


def _threads_lines(doc: dict) -> list[str]:
    pairs = _thread_pairs(doc)
    lines = []
    if pairs:
        low, high = min(pairs, key=lambda p: p[2]), max(pairs, key=lambda p: p[2])
        lines += [
            "",
            f"2 threads / 1 thread (full tick), same run: {len(pairs)} pairs, lowest "
            f"{low[2]:.2f}x ({low[0]} B={low[1]}), highest {high[2]:.2f}x ({high[0]} B={high[1]})",
        ]
    load = doc.get("threads_under_load")
    if load:
        lines.append(
            f"  with another process holding a core: {load['env']} B={load['num_envs']}: "
            f"1 thread {_si(load['steps_per_s_1'])}/s, 2 threads {_si(load['steps_per_s_2'])}/s "
            f"({load['two_vs_one']:.2f}x)"
        )
    return lines


def _train_run_lines(doc: dict) -> list[str]:
    runs = doc.get("train_runs")
    if not runs:
        return []
    names = list(runs["pythons"])
    plan = "; ".join(f"{k}: {' '.join(v)}" for k, v in runs["plan"].items())
    la = runs["load_average"]
    ratios = runs.get("ratios")
    how = (
        f"{runs['rounds']} round{'s' if runs['rounds'] > 1 else ''}: medians; new/base: the "
        "median of the rounds' ratios, best: of the best rounds"
        if ratios
        else "one run each"
    )
    lines = [
        "",
        f"train runs (python -m hybridq.train progress_bar=false, a subprocess each; {plan}; "
        f"{how}; load average {la['start'][0]:.2f} at start, {la['end'][0]:.2f} at end):",
    ]
    for name in names:
        lines.append(f"  {name}: {runs['pythons'][name]}")
    header = "".join(f"{n:>14}" for n in names)
    best = runs.get("best_ratios")
    lines.append(
        f"  {'figure':<40}{header}" + (f"{'new/base':>10}{'best':>8}  target" if ratios else "")
    )
    for fig, label in FIGURE_LABELS.items():
        if fig not in runs["median"][names[0]]:
            continue
        row = "".join(f"{_figure(fig, runs['median'][n][fig]):>14}" for n in names)
        if ratios:
            row += f"{ratios[fig]:>9.3f}x{best[fig]:>7.3f}x"
            if fig in TARGETS:
                op, limit = TARGETS[fig]
                met = ratios[fig] <= limit if op == "<=" else ratios[fig] >= limit
                row += f"  {op} {limit:.3g}: {'met' if met else 'NOT met'}"
        lines.append(f"  {label:<40}{row}")
    return lines


def _int_list(text: str) -> list[int]:
    return [int(x) for x in text.split(",") if x.strip()]


def _str_list(text: str) -> list[str]:
    return [x.strip() for x in text.split(",") if x.strip()]


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m hybridq.bench",
        description="Wall time, compile time and throughput of train runs (optionally against "
        "another checkout's interpreter), and the batched tick against the per-env reference.",
    )
    p.add_argument("--json", action="store_true", help="print a JSON document instead")
    p.add_argument(
        "--quick",
        action="store_true",
        help="a smoke run: 2 envs, B 1 and 1024, 1 thread; a 1000-episode static35 run only",
    )
    p.add_argument("--envs", type=_str_list, default=None, help="comma list of env configs")
    p.add_argument("--agents", type=_str_list, default=None, help="comma list (default: per env)")
    p.add_argument("--batch-sizes", type=_int_list, default=None, help="comma list of B")
    p.add_argument("--threads", type=_int_list, default=None, help="comma list of torch threads")
    p.add_argument("--seconds", type=float, default=0.2, help="timing window (s)")
    p.add_argument(
        "--repeats",
        type=int,
        default=3,
        help="timing windows per rate; with --baseline-python, rounds of the train runs (3)",
    )
    p.add_argument(
        "--episodes",
        type=int,
        default=None,
        help="episodes of the static35 runs (default: the config's; 0: skip them)",
    )
    p.add_argument(
        "--long-run",
        type=shlex.split,
        default=shlex.split(LONG_RUN),
        metavar="OVERRIDES",
        help=f"train overrides of the long run (default: '{LONG_RUN}')",
    )
    p.add_argument(
        "--long-episodes",
        type=int,
        default=None,
        help=f"episodes of the long run (default {LONG_EPISODES}; 0: skip it)",
    )
    p.add_argument(
        "--no-compile",
        dest="compile",
        action="store_false",
        help="skip the first run with an empty kernel cache",
    )
    p.add_argument(
        "--baseline-python",
        metavar="PATH",
        default=None,
        help="another checkout's python (e.g. ../base/.venv/bin/python): the train runs "
        "alternate between it and this one; prints each figure's ratio new/baseline",
    )
    p.add_argument(
        "--runs-only", action="store_true", help="only the train runs (no in-process sections)"
    )
    p.add_argument("--progress", action="store_true", help="progress lines on stderr")
    p.add_argument(
        "--no-load", dest="load", action="store_false", help="skip 2 threads with a core busy"
    )
    p.add_argument("--no-startup", dest="startup", action="store_false", help="skip start-up")
    p.add_argument("--no-eval", dest="eval", action="store_false", help="skip evaluation times")
    p.add_argument(
        "--no-sb3", dest="sb3", action="store_false",
        help="skip the SB3 adapter's rate and PPO's fps (run only with the extra sb3)",
    )  # fmt: skip
    args = p.parse_args(argv)
    if args.quick:
        args.envs = args.envs or ["static35", "dynamic35"]
        args.batch_sizes = args.batch_sizes or [1, 1024]
        args.threads = args.threads or [1]
        args.episodes = QUICK_EPISODES if args.episodes is None else args.episodes
        args.long_episodes = 0 if args.long_episodes is None else args.long_episodes
        args.compile = False
        args.sb3 = False
    args.envs = args.envs or list(SHIPPED_ENVS)
    args.batch_sizes = args.batch_sizes or list(BATCH_SIZES)
    args.threads = args.threads or list(THREADS)
    args.long_episodes = LONG_EPISODES if args.long_episodes is None else args.long_episodes
    if any(b < 1 for b in args.batch_sizes) or any(t < 1 for t in args.threads):
        p.error("batch sizes and thread counts must be positive")
    if args.repeats < 1 or (args.episodes or 0) < 0 or args.long_episodes < 0:
        p.error("--repeats must be positive, --episodes and --long-episodes >= 0")
    if args.baseline_python and not os.access(args.baseline_python, os.X_OK):
        p.error(f"--baseline-python: {args.baseline_python} is not an executable")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--soak" in argv:
        argv.remove("--soak")
        try:
            soak = importlib.import_module("hybridq.soak")
        except ModuleNotFoundError as exc:
            if exc.name != "hybridq.soak":
                raise
            print("error: --soak needs hybridq/soak.py, which is not installed", file=sys.stderr)
            return 2
        return soak.main(argv)
    args = parse_args(argv)
    try:
        doc = run(args)
    except RunFailed as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    print(json.dumps(doc, indent=2) if args.json else format_report(doc))
    return 0


if __name__ == "__main__":
    sys.exit(main())
