"""`python -m hybridq.animate RUN_DIR [--out FILE.gif]`: a GIF of one greedy episode
(`hybridq.records.animation`).

The episode is the run's `route.json` (env 0 of the evaluation after training), or, with
`--episodes-seed N`, one fresh greedy episode with the saved table (`evaluation_route(run,
episodes=1, seed=N)`). A run without a route.json, or with one recorded before routes held every
tick's state (older runs), gets its route recorded again by the run's evaluation (the same
episode).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from hybridq.evaluate import evaluation_route
from hybridq.records.animation import DEFAULT_FPS, DEFAULT_MAX_FRAMES, GIF_NAME, write_route_gif
from hybridq.records.plots import RouteRecordError, RunRecordsError
from hybridq.records.run_folder import CheckpointError, RunFolderBusy, finished_run


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m hybridq.animate",
        description=(
            "Animate one greedy episode of a trained run as a GIF: grid, obstacles, movers, the "
            "robot with its heading and three sensor rays (coloured by reading), goal, step "
            "counter. Uses RUN_DIR/route.json unless --episodes-seed asks for a fresh episode."
        ),
    )
    parser.add_argument("run_dir", type=Path, help="a hybridq.train run folder (with q_table.pt)")
    parser.add_argument(
        "--out", type=Path, default=None, help=f"GIF to write (default RUN_DIR/plots/{GIF_NAME})"
    )
    parser.add_argument(
        "--episodes-seed", type=int, default=None, metavar="N",
        help="run one fresh greedy episode with evaluation seed N (mover phases) instead of "
        "replaying route.json",
    )  # fmt: skip
    parser.add_argument("--fps", type=int, default=DEFAULT_FPS, help="frames (ticks) per second")
    parser.add_argument(
        "--max-frames", type=int, default=DEFAULT_MAX_FRAMES,
        help="longest GIF in ticks (a timed-out episode is cut, its last pose kept)",
    )  # fmt: skip
    args = parser.parse_args(argv)
    if args.fps < 1 or args.max_frames < 2:
        parser.error("--fps must be >= 1 and --max-frames >= 2")

    def write(route: list[dict] | None) -> Path:
        return write_route_gif(
            args.run_dir, args.out, route=route, fps=args.fps, max_frames=args.max_frames
        )

    try:
        with finished_run(args.run_dir, "the GIF"):
            if args.episodes_seed is not None:
                out = write(evaluation_route(args.run_dir, episodes=1, seed=args.episodes_seed))
            else:
                try:
                    out = write(None)
                except RouteRecordError as exc:
                    print(f"note: {exc}; recording the route again with the run's evaluation",
                          file=sys.stderr)  # fmt: skip
                    out = write(evaluation_route(args.run_dir))
    except (RunRecordsError, CheckpointError, RunFolderBusy, ValueError, KeyError) as exc:
        print(f"error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
