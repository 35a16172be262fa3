"""`python -m hybridq.plot RUN_DIR`: a run's pictures in `RUN_DIR/plots/` (`hybridq.records.plots`).

The route picture draws the run's `route.json`; a run without one, or with one recorded before
routes held every tick's state (older runs), gets its route recorded again by the run's
evaluation (`hybridq.evaluate.evaluation_route`: the same greedy episode).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    # numpy's BLAS on one thread (hybridq.train.single_threaded_blas), set before numpy loads:
    # no thread runs when the figure child forks
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    from hybridq.evaluate import evaluation_route
    from hybridq.records.plots import (
        FigureChild,
        RouteRecordError,
        RunRecordsError,
        write_run_plots,
    )
    from hybridq.records.run_folder import CheckpointError, RunFolderBusy, finished_run

    parser = argparse.ArgumentParser(
        prog="python -m hybridq.plot",
        description=(
            "Write a run's pictures into RUN_DIR/plots/: reward, steps, Q-change, epsilon and "
            "outcome shares per episode (raw, faint, with a moving average of "
            "min(200, episodes // 10) episodes), and route.png (map, A* path, mover patrols, "
            "the greedy route coloured by the branch that chose each action)."
        ),
    )
    parser.add_argument("run_dir", type=Path, help="a hybridq.train run folder")
    args = parser.parse_args(argv)
    child = FigureChild.fork()  # now, before anything starts threads
    try:
        with finished_run(args.run_dir, "plots/"):
            try:
                paths = write_run_plots(args.run_dir, child=child)
            except RouteRecordError as exc:
                print(f"note: {exc}; recording the route again with the run's evaluation",
                      file=sys.stderr)  # fmt: skip
                route = evaluation_route(args.run_dir)
                paths = write_run_plots(args.run_dir, route=route, child=child)
    except (RunRecordsError, CheckpointError, RunFolderBusy, ValueError, KeyError) as exc:
        print(f"error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    finally:
        if child is not None:
            child.close()
    for p in paths:
        print(f"wrote {p}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
