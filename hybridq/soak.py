"""Soak test: train for a fixed wall-clock time and check that memory stays flat.

`python -m hybridq.soak [--minutes 10] [--env dynamic35] [--agent hybrid] [OVERRIDE ...]`
(`hybridq.bench --soak` calls `main(argv)`).

It runs the training tick of `hybridq.train` (`learning.loop.TrainLoop`: act, step, reward,
batched update, finite check) over `num_envs` envs, episode after episode, for `--minutes` of
wall-clock time.
The epsilon schedule restarts every `agent.episodes` episodes (so exploration, and the spread
of touched table entries, never dies out) and the Q-convergence snapshot of every logging point
is taken as in training. Nothing is written to disk.

Memory: resident set size (VmRSS of /proc/self/status) is read at start (before building),
after a warm-up (the Q-table, its update scratch, the world and a first convergence snapshot
allocated and touched), once per `--report-every` seconds and at the end. The run fails (exit
code 1) if RSS grows after the warm-up by more than the Q-table's full footprint (values plus
update scratch, as if none of it had been resident yet) plus `--slack-mib` (default 32 MiB) for
allocator caches and Python objects. A leak of a few hundred bytes per tick shows up in a
10-minute soak of dynamic35 (some 10^5 ticks).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import torch
from hydra.errors import HydraException
from omegaconf.errors import OmegaConfBaseException

from hybridq.config.build import build
from hybridq.config.schema import ConfigError, compose_config, validate
from hybridq.learning.loop import NonFiniteQ, TrainLoop
from hybridq.learning.qlog import QChange, drain
from hybridq.learning.qtable import TableTooLarge, epsilon_at, footprint_bytes
from hybridq.maps.scenario import MapError
from hybridq.planning.astar import GoalUnreachable
from hybridq.records.error_lines import hydra_error_line, one_line

MIB = 2**20
STATUS = Path("/proc/self/status")
WARMUP_SECONDS = 1.0  # at least this long, and at least one logging point, before the baseline


def rss_bytes() -> int:
    """Resident set size of this process (VmRSS), in bytes; 0 where /proc is unavailable."""
    try:
        for line in STATUS.read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m hybridq.soak",
        description="Train for a fixed time; report throughput and memory; exit 1 if RSS grows.",
    )
    parser.add_argument("--minutes", type=float, default=10.0, help="wall-clock minutes (10)")
    parser.add_argument("--env", default="dynamic35", help="env config (dynamic35)")
    parser.add_argument("--agent", default="hybrid", help="agent config (hybrid)")
    parser.add_argument(
        "--report-every", type=float, default=60.0, metavar="S", help="seconds per line (60)"
    )
    parser.add_argument(
        "--slack-mib",
        type=float,
        default=32.0,
        help="RSS growth allowed beyond the Q-table footprint, MiB (32)",
    )
    parser.add_argument(
        "overrides", nargs="*", metavar="KEY=VALUE", help="more config overrides (num_envs=512)"
    )
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the soak; returns 0 (memory flat), 1 (RSS grew too much) or 2 (bad input)."""
    args = build_parser().parse_args(argv)
    if not (args.minutes >= 0 and math.isfinite(args.minutes)):
        print(f"error: --minutes must be >= 0, not {args.minutes}", file=sys.stderr)
        return 2
    rss_start = rss_bytes()
    try:
        cfg = compose_config([f"env={args.env}", f"agent={args.agent}", *args.overrides])
    except (HydraException, OmegaConfBaseException) as exc:  # unknown option, key or type
        print(f"error: {hydra_error_line(exc)}", file=sys.stderr)
        return 2
    except ConfigError as exc:  # a number for a true/false key
        print(f"error: {one_line(exc)}", file=sys.stderr)
        return 2
    try:
        validate(cfg)
        torch.set_num_threads(int(cfg.num_threads))
        parts = build(cfg)
    except (MapError, ConfigError, GoalUnreachable, TableTooLarge) as exc:
        print(f"error: {one_line(exc)}", file=sys.stderr)
        return 2
    loop = TrainLoop(cfg, parts, track_writes=True)
    table = parts.table
    episodes_per_cycle, log_every = int(cfg.agent.episodes), int(cfg.log_every)
    eps_start, eps_end = float(parts.eps_start), float(cfg.agent.eps_end)
    allowed = footprint_bytes(table.num_states, table.num_actions) + args.slack_mib * MIB
    B = loop.world.num_envs
    print(
        f"soak: {cfg.agent.name} on {cfg.env.name}, {B} envs, {table.num_states} states x "
        f"{table.num_actions} actions, {args.minutes:g} min; RSS at start {rss_start / MIB:.1f} MiB"
    )

    done, q_change = 0, QChange(table.values, logged=loop.writes is not None)
    t0 = time.perf_counter()
    deadline = t0 + 60.0 * args.minutes
    baseline: int | None = None
    t_report, ticks_report, steps_report = t0, 0, 0
    try:
        while True:
            now = time.perf_counter()
            if baseline is None and now - t0 >= WARMUP_SECONDS and done >= log_every:
                baseline = rss_bytes()
                print(
                    f"soak: RSS after warm-up {baseline / MIB:.1f} MiB (allowed growth "
                    f"{allowed / MIB:.1f} MiB)"
                )
            if now >= deadline and baseline is not None:
                break
            if now - t_report >= args.report_every:
                _report(now - t0, loop, done, now - t_report, ticks_report, steps_report)
                t_report, ticks_report, steps_report = now, loop.ticks, loop.env_steps
            epsilon = epsilon_at(done % episodes_per_cycle, eps_start, eps_end, episodes_per_cycle)
            finished = loop.tick(epsilon)
            if finished is not None:
                previous, done = done, done + len(finished.returns)
                if done // log_every > previous // log_every:  # as train(): q_delta
                    q_change.add(drain(loop.writes))
                    q_change.measure()
    except NonFiniteQ as exc:
        print(f"error: {one_line(exc)}", file=sys.stderr)
        return 1
    elapsed = time.perf_counter() - t0
    rss_end = rss_bytes()
    growth = rss_end - baseline
    ok = growth <= allowed
    print(
        f"soak: {loop.ticks:,} ticks, {done:,} episodes, {loop.env_steps:,} env steps in "
        f"{elapsed:.1f} s ({loop.env_steps / max(elapsed, 1e-9):,.0f} steps/s); RSS start "
        f"{rss_start / MIB:.1f} MiB, after warm-up {baseline / MIB:.1f} MiB, end "
        f"{rss_end / MIB:.1f} MiB: grew {growth / MIB:+.1f} MiB, allowed {allowed / MIB:.1f} MiB "
        f"(Q-table + update scratch {(allowed - args.slack_mib * MIB) / MIB:.1f} MiB + slack "
        f"{args.slack_mib:g} MiB): {'OK' if ok else 'FAIL'}"
    )
    return 0 if ok else 1


def _report(elapsed, loop, done, window, ticks_then, steps_then) -> None:
    sps = (loop.env_steps - steps_then) / max(window, 1e-9)
    print(
        f"soak: {elapsed / 60:5.1f} min  {loop.ticks:>9,} ticks  {done:>10,} episodes  "
        f"{sps:>11,.0f} steps/s  RSS {rss_bytes() / MIB:8.1f} MiB",
        flush=True,
    )


if __name__ == "__main__":
    sys.exit(main())
