"""Throughput benchmark: `python -m hybridq.bench [--json] [--quick] [options]`.

Measures, in one process:
- per shipped env, at batch sizes B and torch thread counts T: env-only ticks/s (`World.step`
  with pre-drawn random actions) and full training ticks/s (act + step + rewards + Q update +
  bookkeeping: `hybridq.learning.loop.TrainLoop.tick_into`, the tick `train` runs), the latter with
  both tick backends (`fused`, the default, and `torch`); env-steps/s = ticks/s x B;
- at B = 1024 and 4096, the full tick against its floor (`hybridq.tick_floor`: a compiled
  loop of only the work no tick can skip, timed in turn with the tick): ns per env-step and
  their ratio;
- the plain-Python per-env reference (`hybridq.learning.reference`) on the same env and agent,
  env-only and full, timed before and after the env's rows (the best of both, so a slow spell
  of the machine during one timing cannot lift the ratios), and the ratio batched / reference;
- the Gymnasium `VectorEnv` (`hybridq.gym`, if gymnasium is installed) at `GYM_NUM_ENVS` robots:
  env-steps/s of its `step` (encoding observations, rewards, autoreset infos) next to
  `World.step` alone on the same env;
- the wall time of `train` (default config, progress bar off, a temporary run folder) for
  10000 episodes on static35 with `q` and with `hybrid`;
- Q-table bytes per env/agent and the peak resident memory of the process;
- the training loop against its ticks: `train` (default config, progress bar and plots off)
  on every shipped env at its default `num_envs`, env-steps per second of the whole training
  loop against those of the ticks inside it (`TrainLoop.tick_seconds`) and of this bench's
  tick at that B;
- 2 threads against 1 with another process holding a core (a busy-loop child process);
- start-up: the process wall time of `python -m hybridq.train --help`, of a default static35
  hybrid run (with and without plots) and of `import torch` alone (the floor);
- greedy evaluation (`eval_episodes`): seconds with and without the cut of looping episodes,
  compiled (backend fused) and on tensors (backend torch), on a table whose policy loops
  (dynamic35, q, waiting).

Rates are wall-clock: each is the best of a few short timing windows, which keeps bursts of
load from other processes out of the number; the load average is printed next to the machine.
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
from hybridq.world.kernels import PARALLEL_MIN_ENVS

SHIPPED_ENVS = ("static8", "static35", "dynamic5x16", "dynamic35", "corridor20")
DEFAULT_AGENT = {"corridor20": "regions"}  # the rest: hybrid
BATCH_SIZES = (1, 64, 256, 1024, 4096)
THREADS = (1, 2)
EPSILON = 0.2  # a mid-schedule epsilon for the full tick (the cost barely depends on it)
REF_ENVS = 32  # reference envs per tick (the joint update needs a batch, as in training)
FLOOR_BATCH_SIZES = (1024, 4096)  # the tick timed against its floor (`tick_floor`) at these B
GYM_ENVS = ("dynamic35",)
GYM_NUM_ENVS = 1024


# ------------------------------------------------------------------------------------------------
# machine


def _numba_version() -> str:
    try:
        import numba
    except ImportError:
        return "not installed"
    return numba.__version__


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
        "load_average": [round(x, 2) for x in os.getloadavg()],
    }


# ------------------------------------------------------------------------------------------------
# timing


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


def _config(env: str, agent: str, num_envs: int, extra: Sequence[str] = ()):
    return compose_config([f"env={env}", f"agent={agent}", f"num_envs={num_envs}", *extra])


def env_only_tick(
    env: str, agent: str, num_envs: int, ticks: int, read: bool = False
) -> Callable[[], int]:
    """`ticks` world steps per call with random actions drawn up front; `read`: each step's
    `obs.cell`, `obs.sensors` and `done` read as tensors too (the fused step makes its tensors
    when first read)."""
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

    def run_read() -> int:
        for _ in range(ticks):
            res = world.step(actions[k[0] % 64])
            res.obs.cell, res.obs.sensors, res.done  # noqa: B018 - read: made as tensors
            k[0] += 1
        return ticks

    return run_read if read else run


def train_tick(
    env: str, agent: str, num_envs: int, ticks: int, backend: str = "fused"
) -> tuple[Callable[[], int], int]:
    """`ticks` full training ticks per call (`TrainLoop.tick_into`, the tick `train` runs: the
    ended episodes into a records' buffer, emptied here after each tick) with the given tick
    backend; also returns the Q-table bytes."""
    from hybridq.learning.loop import TrainLoop
    from hybridq.records.train_records import EpisodeBuffer

    cfg = _config(env, agent, num_envs, [f"backend={backend}"])
    parts = build(cfg)
    loop = TrainLoop(cfg, parts)
    sink = EpisodeBuffer(parts.world.num_envs)

    def run() -> int:
        for _ in range(ticks):
            loop.tick_into(EPSILON, sink)
        return ticks

    return run, parts.table.nbytes


def gym_vector_ticks(env: str, num_envs: int, ticks: int) -> Callable[[], int]:
    """`ticks` steps per call of `hybridq.gym.HybridQVectorEnv` with pre-drawn random actions."""
    from hybridq.gym import HybridQVectorEnv

    envs = HybridQVectorEnv(env, num_envs)
    envs.reset(seed=0)
    rng = np.random.default_rng(0)
    actions = rng.integers(0, envs.single_action_space.n, (64, num_envs))
    k = [0]

    def run() -> int:
        for _ in range(ticks):
            envs.step(actions[k[0] % 64])
            k[0] += 1
        return ticks

    return run


def gym_rates(envs: Sequence[str], seconds: float, repeats: int) -> list[dict]:
    """VectorEnv against World.step (agent q, as hybridq.gym composes it), one thread."""
    try:
        import gymnasium  # noqa: F401
    except ImportError:
        return []
    torch.set_num_threads(1)
    out = []
    for env in envs:
        world = best_rate(env_only_tick(env, "q", GYM_NUM_ENVS, 4), seconds, repeats)
        vec = best_rate(gym_vector_ticks(env, GYM_NUM_ENVS, 4), seconds, repeats)
        out.append(
            {
                "env": env,
                "num_envs": GYM_NUM_ENVS,
                "world_step_steps_per_s": world["best"] * GYM_NUM_ENVS,
                "vector_env_steps_per_s": vec["best"] * GYM_NUM_ENVS,
                "vector_env_vs_world_step": vec["best"] / world["best"],
            }
        )
    return out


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


def train_run(env: str, agent: str, episodes: int) -> dict:
    """`train` with the default config (progress bar off) into a temporary folder."""
    from hybridq.train import train

    cfg = compose_config(
        [f"env={env}", f"agent={agent}", f"agent.episodes={episodes}", "progress_bar=false"]
    )
    threads = torch.get_num_threads()
    with tempfile.TemporaryDirectory(prefix="hybridq-bench-") as run_dir:
        t0 = time.perf_counter()
        result = train(cfg, Path(run_dir))
        wall = time.perf_counter() - t0
    torch.set_num_threads(threads)
    return {
        "env": env,
        "agent": agent,
        "episodes": int(result["episodes"]),
        "num_envs": int(cfg.num_envs),
        "num_threads": int(cfg.num_threads),
        "wall_seconds": wall,
        "train_seconds": float(result["train_seconds"]),
        "env_steps": int(result["env_steps"]),
        "success_rate": float(result["success_rate"]),
    }


def loop_run(env: str, agent: str) -> dict:
    """`train` (default config, progress bar and plots off) on `env`: the training loop's
    env-steps/s against those of the ticks inside it."""
    from hybridq.train import train

    cfg = compose_config([f"env={env}", f"agent={agent}", "progress_bar=false", "plots=false"])
    threads = torch.get_num_threads()
    timing: dict = {}
    with tempfile.TemporaryDirectory(prefix="hybridq-bench-") as run_dir:
        result = train(cfg, Path(run_dir), timing)
    torch.set_num_threads(threads)
    steps, loop_s, tick_s = result["env_steps"], result["train_seconds"], timing["tick_seconds"]
    return {
        "env": env,
        "agent": agent,
        "num_envs": int(cfg.num_envs),
        "env_steps": int(steps),
        "train_seconds": float(loop_s),
        "tick_seconds": float(tick_s),
        "loop_steps_per_s": steps / loop_s,
        "tick_steps_per_s": steps / tick_s,
        "loop_vs_tick": tick_s / loop_s,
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
            settle = time.perf_counter()
            while time.perf_counter() - settle < 0.3:  # the kernel choice tries its variants
                fn()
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


def _wall(argv: Sequence[str]) -> float:
    # bytecode caching on, as for a user: with PYTHONDONTWRITEBYTECODE set (some sandboxes and
    # containers set it) every run compiles hybridq's modules again (~0.3 s here)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    t0 = time.perf_counter()
    subprocess.run(argv, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    return time.perf_counter() - t0


def startup_times(repeats: int = 2) -> dict:
    """Process wall seconds (best of `repeats`, after one run that fills the bytecode and
    kernel caches) of the start-up figures."""
    py = sys.executable
    out = {}
    with tempfile.TemporaryDirectory(prefix="hybridq-bench-") as tmp:
        run = [py, "-m", "hybridq.train", "env=static35", "agent=hybrid", "progress_bar=false"]
        cases = {
            "import_torch": [py, "-c", "import torch"],
            "train_help": [py, "-m", "hybridq.train", "--help"],
            "static35_hybrid_run": [*run, f"hydra.run.dir={tmp}/a"],
            "static35_hybrid_run_no_plots": [*run, "plots=false", f"hydra.run.dir={tmp}/b"],
        }
        _wall([*run, "plots=false", f"hydra.run.dir={tmp}/warm"])
        for name, argv in cases.items():
            out[name] = min(_wall(argv) for _ in range(repeats))
    return out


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
# the benchmark


def run(args: argparse.Namespace) -> dict:
    t_start = time.perf_counter()
    machine = machine_info()
    threads_before = torch.get_num_threads()
    seconds, repeats = (0.1, 2) if args.quick else (args.seconds, args.repeats)
    results, reference, memory = [], [], {}
    for env in args.envs:
        agents = args.agents or [DEFAULT_AGENT.get(env, "hybrid")]
        for agent in agents:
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
                env_fn = env_only_tick(env, agent, b, ticks)
                full_fn, qbytes = train_tick(env, agent, b, ticks, "fused")
                torch_fn, _ = train_tick(env, agent, b, ticks, "torch")
                memory[f"{env}/{agent}"] = qbytes
                fns = {"env": env_fn, "fused": full_fn, "torch": torch_fn}
                if b == 1:
                    fns["env_read"] = env_only_tick(env, agent, b, ticks, read=True)
                if b in FLOOR_BATCH_SIZES and 1 in args.threads:  # against the 1-thread tick
                    fns["floor"] = floor_ticks(b, ticks)
                measured = interleaved_rates(fns, args.threads, seconds, repeats, ("floor",))
                for t in args.threads:
                    e, f, ft = (measured[k, t] for k in ("env", "fused", "torch"))
                    row = {
                        "env": env,
                        "agent": agent,
                        "num_envs": b,
                        "threads": t,
                        "env_ticks_per_s": e["best"],
                        "env_steps_per_s": e["best"] * b,
                        "train_ticks_per_s": f["best"],
                        "train_steps_per_s": f["best"] * b,
                        "train_ticks_per_s_median": f["median"],
                        "cpu_per_wall": f["cpu_per_wall"],
                        "torch_train_steps_per_s": ft["best"] * b,
                    }
                    if b == 1:
                        row["env_read_steps_per_s"] = measured["env_read", t]["best"]
                    if "floor" in fns:  # one-thread work, timed once a round
                        floor = measured["floor", 1]["best"] * b
                        row["floor_steps_per_s"] = floor
                        row["train_vs_floor"] = floor / row["train_steps_per_s"]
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
                {
                    "env": env,
                    "agent": agent,
                    "env_only_steps_per_s": ref_env,
                    "train_steps_per_s": ref_full,
                }
            )
            for row in rows:
                row["env_vs_reference"] = row["env_steps_per_s"] / ref_env
                row["train_vs_reference"] = row["train_steps_per_s"] / ref_full
                row["torch_train_vs_reference"] = row["torch_train_steps_per_s"] / ref_full
                if "env_read_steps_per_s" in row:
                    row["env_read_vs_reference"] = row["env_read_steps_per_s"] / ref_env
            results += rows
    gym = gym_rates(GYM_ENVS, seconds, repeats)
    torch.set_num_threads(threads_before)
    train_runs = []
    if args.episodes > 0:
        for agent in ("q", "hybrid"):
            train_runs.append(train_run("static35", agent, args.episodes))
    torch.set_num_threads(1)
    loops = []
    if args.loops:
        for env in args.envs:
            loops.append(loop_run(env, DEFAULT_AGENT.get(env, "hybrid")))
            tick = [
                r for r in results
                if r["env"] == env and r["num_envs"] == loops[-1]["num_envs"] and r["threads"] == 1
            ]  # fmt: skip
            if tick:
                loops[-1]["bench_tick_steps_per_s"] = tick[0]["train_steps_per_s"]
                loops[-1]["loop_vs_bench_tick"] = (
                    loops[-1]["loop_steps_per_s"] / tick[0]["train_steps_per_s"]
                )
    loaded = None
    if args.load and 2 in args.threads and (os.cpu_count() or 1) > 1:
        env = "dynamic35" if "dynamic35" in args.envs else args.envs[0]
        loaded = threads_under_load(env, DEFAULT_AGENT.get(env, "hybrid"), 4096, seconds, repeats)
    torch.set_num_threads(threads_before)
    startup = startup_times() if args.startup else {}
    evaluation = eval_times() if args.eval else {}
    torch.set_num_threads(threads_before)
    machine["load_average_end"] = [round(x, 2) for x in os.getloadavg()]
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
        "gym": gym,
        "train_runs": train_runs,
        "loops": loops,
        "threads_under_load": loaded,
        "startup_seconds": startup,
        "evaluation": evaluation,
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


def format_report(doc: dict) -> str:
    m = doc["machine"]
    lines = [
        f"machine: {m['cpu']}, {m['cores']} cores ({m['logical_cpus']} logical CPUs); "
        f"python {m['python']}, torch {m['torch']}, numpy {m['numpy']}, "
        f"numba {m.get('numba', 'n/a')}",
        f"load average {m['load_average'][0]:.2f} at start, "
        f"{m.get('load_average_end', [float('nan')])[0]:.2f} at end; rates: best of "
        f"{doc['settings']['windows']} windows of {doc['settings']['window_seconds']} s",
        "",
        "train = the full training tick (TrainLoop.tick_into) with backend=fused (the default);",
        "torch train = the same tick with backend=torch; env = World.step alone (fused)",
        "",
        f"{'env':<12}{'agent':<8}{'B':>6}{'T':>3}{'env ticks/s':>13}{'env steps/s':>13}"
        f"{'train ticks/s':>15}{'train steps/s':>15}{'ns/step':>9}{'torch train':>13}"
        f"{'x ref env':>11}{'x ref train':>12}{'x ref torch':>12}",
    ]
    for r in doc["results"]:
        lines.append(
            f"{r['env']:<12}{r['agent']:<8}{r['num_envs']:>6}{r['threads']:>3}"
            f"{_si(r['env_ticks_per_s']):>13}{_si(r['env_steps_per_s']):>13}"
            f"{_si(r['train_ticks_per_s']):>15}{_si(r['train_steps_per_s']):>15}"
            f"{1e9 / r['train_steps_per_s']:>9.0f}"
            f"{_si(r['torch_train_steps_per_s']):>13}"
            f"{r['env_vs_reference']:>10.1f}x{r['train_vs_reference']:>11.1f}x"
            f"{r['torch_train_vs_reference']:>11.1f}x"
        )
    lines += _floor_lines(doc)
    lines += [
        "",
        "reference (plain Python, one env at a time; env-steps/s = per-env ticks/s; the best "
        "of its timings before and after the env's rows):",
    ]
    for r in doc["reference"]:
        lines.append(
            f"  {r['env']:<12}{r['agent']:<8} env-only {_si(r['env_only_steps_per_s']):>8}/s"
            f"   full tick {_si(r['train_steps_per_s']):>8}/s"
        )
    if doc.get("gym"):
        lines += ["", "Gymnasium VectorEnv (hybridq.gym, agent q, 1 thread) vs World.step alone:"]
        for r in doc["gym"]:
            lines.append(
                f"  {r['env']:<12} B={r['num_envs']}: VectorEnv.step "
                f"{_si(r['vector_env_steps_per_s'])} env-steps/s, World.step "
                f"{_si(r['world_step_steps_per_s'])}/s ({r['vector_env_vs_world_step']:.2f}x)"
            )
    if doc["train_runs"]:
        lines += ["", "train (default config, progress bar off):"]
        for r in doc["train_runs"]:
            lines.append(
                f"  {r['env']} {r['agent']:<7} {r['episodes']} episodes: wall "
                f"{r['wall_seconds']:.2f} s (training loop {r['train_seconds']:.2f} s, "
                f"{r['env_steps']:,} env-steps, {r['num_envs']} envs, "
                f"{r['num_threads']} threads), eval success {r['success_rate']:.0%}"
            )
    lines += _threads_lines(doc)
    if doc.get("loops"):
        lines += [
            "",
            "training loop vs its ticks (train, default config, progress bar and plots off, 1 "
            "thread; steps/s = env-steps per second):",
        ]
        for r in doc["loops"]:
            bench = r.get("bench_tick_steps_per_s")
            vs_bench = (
                f", bench tick at B={r['num_envs']} {_si(bench)}/s: "
                f"loop/bench tick {r['loop_vs_bench_tick']:.2f}"
                if bench
                else ""
            )
            lines.append(
                f"  {r['env']:<12}{r['agent']:<8} B={r['num_envs']}: loop "
                f"{_si(r['loop_steps_per_s'])}/s ({r['train_seconds']:.2f} s), its ticks "
                f"{_si(r['tick_steps_per_s'])}/s "
                f"({r['tick_seconds']:.2f} s): loop/tick {r['loop_vs_tick']:.2f}{vs_bench}"
            )
    if doc.get("startup_seconds"):
        st = doc["startup_seconds"]
        lines += [
            "",
            "start-up (process wall, best of 2): "
            f"python -m hybridq.train --help {st['train_help']:.2f} s; default static35 hybrid "
            f"run {st['static35_hybrid_run']:.2f} s ({st['static35_hybrid_run_no_plots']:.2f} s "
            f"with plots=false); import torch alone {st['import_torch']:.2f} s",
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
        fused, torch_cut = ev["fused_seconds_cut"], ev["torch_seconds_cut"]
        lines.append(f"  compiled vs tensor ops, with the cut: {torch_cut / fused:.1f}x faster")
    lines += _summary_lines(doc)
    mem = doc["memory"]
    lines += ["", "memory:"]
    for k, v in mem["q_table_bytes"].items():
        lines.append(f"  Q-table {k}: {v / 2**20:.1f} MiB (update scratch: 2x that)")
    lines.append(f"  peak RSS of this process: {mem['peak_rss_bytes'] / 2**20:.0f} MiB")
    lines.append(f"total bench time {doc['seconds']:.0f} s")
    return "\n".join(lines)


def _floor_rows(doc: dict) -> list[dict]:
    return [r for r in doc["results"] if r["threads"] == 1 and "train_vs_floor" in r]


def _floor_lines(doc: dict) -> list[str]:
    rows = _floor_rows(doc)
    if not rows:
        return []
    lines = [
        "",
        f"the full tick (fused, 1 thread) against its floor (hybridq/tick_floor.py: per env two "
        f"random {FLOOR_TABLE_BYTES // 2**20} MiB-table row reads, one write, six mover updates; "
        "timed in turn with the tick):",
    ]
    for r in rows:
        lines.append(
            f"  {r['env']:<12}{r['agent']:<8} B={r['num_envs']:<5} tick "
            f"{1e9 / r['train_steps_per_s']:.0f} ns/env-step, floor "
            f"{1e9 / r['floor_steps_per_s']:.0f} ns: {r['train_vs_floor']:.2f}x the floor"
        )
    return lines


def _threads_lines(doc: dict) -> list[str]:
    pairs = _thread_pairs(doc)
    lines = []
    if pairs:
        worst = min(pairs, key=lambda p: p[2])
        lines += [
            "",
            f"2 threads / 1 thread (full tick), same run: {len(pairs)} pairs, lowest "
            f"{worst[2]:.2f}x ({worst[0]} B={worst[1]}), highest {max(p[2] for p in pairs):.2f}x",
        ]
        threaded, same = _split_pairs(pairs)
        if threaded:
            lines.append(
                f"  B >= {PARALLEL_MIN_ENVS} (2 threads may run the threaded kernels): lowest "
                f"{min(threaded):.2f}x, highest {max(threaded):.2f}x"
            )
        if same:
            lines.append(
                f"  B < {PARALLEL_MIN_ENVS} (both run the same one-thread kernels, so the spread "
                f"is this run's noise): {min(same):.2f}x to {max(same):.2f}x"
            )
    load = doc.get("threads_under_load")
    if load:
        lines.append(
            f"  with another process holding a core: {load['env']} B={load['num_envs']}: "
            f"1 thread {_si(load['steps_per_s_1'])}/s, 2 threads {_si(load['steps_per_s_2'])}/s "
            f"({load['two_vs_one']:.2f}x)"
        )
    return lines


def _thread_pairs(doc: dict) -> list[tuple[str, int, float]]:
    one = {(r["env"], r["agent"], r["num_envs"]): r for r in doc["results"] if r["threads"] == 1}
    return [
        (r["env"], r["num_envs"], r["train_steps_per_s"] / base["train_steps_per_s"])
        for r in doc["results"]
        if r["threads"] == 2 and (base := one.get((r["env"], r["agent"], r["num_envs"])))
    ]


def _split_pairs(pairs: list[tuple[str, int, float]]) -> tuple[list[float], list[float]]:
    """The 2-thread/1-thread ratios where 2 threads may run threaded kernels, and where both
    settings run the same one-thread kernels (`max_threads`: B < `PARALLEL_MIN_ENVS`)."""
    threaded = [p[2] for p in pairs if p[1] >= PARALLEL_MIN_ENVS]
    return threaded, [p[2] for p in pairs if p[1] < PARALLEL_MIN_ENVS]


def _summary_lines(doc: dict) -> list[str]:
    """The speed targets' figures in one place (ratios of this run)."""
    out = []
    for r in doc["results"]:
        if r["env"] == "dynamic35" and r["threads"] == 1 and r["num_envs"] in (1, 1024):
            out.append(
                f"  dynamic35 {r['agent']} B={r['num_envs']}: full tick "
                f"{r['train_vs_reference']:.1f}x the reference "
                f"({1e9 / r['train_steps_per_s']:.0f} ns/env-step), World.step "
                f"{r['env_vs_reference']:.1f}x"
                + (
                    f" ({r['env_read_vs_reference']:.2f}x reading obs.cell, obs.sensors and "
                    "done as tensors)"
                    if "env_read_vs_reference" in r
                    else ""
                )
            )
    floors = [r for r in _floor_rows(doc) if r["env"] == "dynamic35"]
    if floors:
        out.append(
            "  dynamic35 full tick / its floor (1 thread): "
            + ", ".join(
                f"B={r['num_envs']} {r['train_vs_floor']:.2f}x ({1e9 / r['train_steps_per_s']:.0f}"
                f" vs {1e9 / r['floor_steps_per_s']:.0f} ns)"
                for r in floors
            )
        )
    if doc.get("loops"):
        worst = min(doc["loops"], key=lambda r: r["loop_vs_tick"])
        out.append(f"  loop/tick lowest: {worst['loop_vs_tick']:.2f} ({worst['env']})")
    pairs = _thread_pairs(doc)
    if pairs:
        threaded, same = _split_pairs(pairs)
        noise = f"; same-kernel rows (noise) {min(same):.2f}-{max(same):.2f}x" if same else ""
        low = f" (B >= {PARALLEL_MIN_ENVS}: {min(threaded):.2f}x{noise})" if threaded else ""
        out.append(f"  2 threads / 1 thread lowest: {min(p[2] for p in pairs):.2f}x{low}")
    if doc.get("threads_under_load"):
        out.append(f"  ... with a core busy: {doc['threads_under_load']['two_vs_one']:.2f}x")
    return ["", "summary:", *out] if out else []


def _int_list(text: str) -> list[int]:
    return [int(x) for x in text.split(",") if x.strip()]


def _str_list(text: str) -> list[str]:
    return [x.strip() for x in text.split(",") if x.strip()]


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m hybridq.bench",
        description="Throughput of the batched tick against the per-env reference.",
    )
    p.add_argument("--json", action="store_true", help="print a JSON document instead")
    p.add_argument(
        "--quick", action="store_true", help="a smoke run: 2 envs, B 1 and 1024, 1 thread"
    )
    p.add_argument("--envs", type=_str_list, default=None, help="comma list of env configs")
    p.add_argument("--agents", type=_str_list, default=None, help="comma list (default: per env)")
    p.add_argument("--batch-sizes", type=_int_list, default=None, help="comma list of B")
    p.add_argument("--threads", type=_int_list, default=None, help="comma list of torch threads")
    p.add_argument("--seconds", type=float, default=0.2, help="timing window (s)")
    p.add_argument("--repeats", type=int, default=3, help="timing windows per rate")
    p.add_argument(
        "--episodes", type=int, default=None, help="static35 train runs (0: skip; def. 10000)"
    )
    p.add_argument("--progress", action="store_true", help="progress lines on stderr")
    p.add_argument("--no-loops", dest="loops", action="store_false", help="skip loop vs tick")
    p.add_argument(
        "--no-load", dest="load", action="store_false", help="skip 2 threads with a core busy"
    )
    p.add_argument("--no-startup", dest="startup", action="store_false", help="skip start-up")
    p.add_argument("--no-eval", dest="eval", action="store_false", help="skip evaluation times")
    args = p.parse_args(argv)
    if args.quick:
        args.envs = args.envs or ["static35", "dynamic35"]
        args.batch_sizes = args.batch_sizes or [1, 1024]
        args.threads = args.threads or [1]
        args.episodes = 1000 if args.episodes is None else args.episodes
    args.envs = args.envs or list(SHIPPED_ENVS)
    args.batch_sizes = args.batch_sizes or list(BATCH_SIZES)
    args.threads = args.threads or list(THREADS)
    args.episodes = 10000 if args.episodes is None else args.episodes
    if any(b < 1 for b in args.batch_sizes) or any(t < 1 for t in args.threads):
        p.error("batch sizes and thread counts must be positive")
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
    doc = run(args)
    print(json.dumps(doc, indent=2) if args.json else format_report(doc))
    return 0


if __name__ == "__main__":
    sys.exit(main())
