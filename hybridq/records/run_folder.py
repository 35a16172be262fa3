"""The run folder: the names of its files, the errors about it, and its lock.

Torch-free, so that the command line (`hybridq.train`'s argument handling, `--help`) can take
the lock and name the folder before the training machinery (and torch) is imported. What is
written into the folder is `run_files.py`'s.
"""

from __future__ import annotations

import errno
import fcntl
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

CHECKPOINT = "q_table.pt"
EPISODES_CSV = "episodes.csv"
EVAL_JSON = "eval.json"
CURVES_CSV = "curves.csv"  # the TensorBoard scalars, one row per logging point
ROUTE_JSON = "route.json"  # one greedy evaluation episode, tick by tick (env 0)
TENSORBOARD_DIR = "tb"
LOCK_FILE = ".lock"  # held (flock) by the process that trains in the folder; holds its PID
# Everything train() writes into a run folder.
RUN_RECORDS = (EPISODES_CSV, CURVES_CSV, TENSORBOARD_DIR, CHECKPOINT, EVAL_JSON, ROUTE_JSON)


class CheckpointError(RuntimeError):
    """A checkpoint that is missing, unreadable, or does not fit the run."""


class RunFolderBusy(RuntimeError):
    """Another live process holds the run folder's lock; the message names its PID (`holder`)."""

    def __init__(self, message: str, holder: str = "?") -> None:
        super().__init__(message)
        self.holder = holder


class RunFolderUnwritable(RuntimeError):
    """The run folder (or a file in it) cannot be created or written; one-line message."""


def run_folder_of(path: str | Path) -> Path:
    """The run folder that `path` names: the folder itself or its `q_table.pt`.

    Raises `CheckpointError` for anything else (another file, a missing path), naming what
    was expected, so `resume=RUN/eval.json` is not mistaken for a corrupt checkpoint.
    """
    path = Path(path)
    if path.is_dir():
        return path
    if path.name == CHECKPOINT and path.is_file():
        return path.parent
    if not path.exists():
        raise CheckpointError(f"{path}: no such run folder or checkpoint file")
    raise CheckpointError(
        f"{path}: not a run folder or its {CHECKPOINT} (expected a folder holding "
        f"{CHECKPOINT}, or the path of that file)"
    )


def write_error(exc: OSError, run_dir: Path) -> RunFolderUnwritable:
    """`exc` (from writing into `run_dir`) as one line naming the path and the reason."""
    run_dir = Path(run_dir)
    where = f"{exc.filename}: " if exc.filename and Path(exc.filename) != run_dir else ""
    reason = exc.strerror or type(exc).__name__
    if exc.errno in (errno.EEXIST, errno.ENOTDIR):
        reason += " (a file is in the way of the run folder)"
    return RunFolderUnwritable(f"cannot write the run folder {run_dir}: {where}{reason}")


_HELD_LOCKS: dict[Path, int] = {}  # resolved run folder -> open lock file descriptor


def lock_run_folder(run_dir: Path) -> None:
    """Take the exclusive lock of `run_dir` for this process (creating the folder), or raise
    `RunFolderBusy` naming the PID that holds it. Re-entrant within one process.

    `flock` on `run_dir/.lock`: the kernel drops it when the holder exits, even by SIGKILL, so a
    killed run never leaves a stale lock; the file's content (the PID) is only for the message.
    """
    run_dir = Path(run_dir)
    key = run_dir.resolve()
    if key in _HELD_LOCKS:
        return
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        fd = os.open(run_dir / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o666)
    except OSError as exc:
        raise write_error(exc, run_dir) from None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
        os.close(fd)
        raise RunFolderBusy(
            f"{run_dir}: run folder in use by another run (PID {holder}); wait for it to end "
            "or choose another folder (hydra.run.dir=...)",
            holder,
        ) from None
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    except OSError:
        pass  # a full disk: the lock holds all the same, only the PID is not recorded
    _HELD_LOCKS[key] = fd


def unlock_run_folder(run_dir: Path) -> None:
    """Release the lock `lock_run_folder` took (no-op if this process does not hold it)."""
    fd = _HELD_LOCKS.pop(Path(run_dir).resolve(), None)
    if fd is not None:
        os.close(fd)  # closing the only descriptor releases the flock


@contextmanager
def finished_run(run_dir: Path, writes: str) -> Iterator[None]:
    """Hold `run_dir`'s lock while a command (evaluate, plot, animate) writes `writes` from
    the run's checkpoint: while a run trains there, `RunFolderBusy` ("training in progress"),
    since its checkpoint is a mid-run one and the run ends by writing those files itself. A
    folder whose lock file cannot be written is read unlocked (no run can train there)."""
    run_dir = Path(run_dir)
    held = run_dir.resolve() in _HELD_LOCKS
    taken = False
    if run_dir.is_dir() and not held:
        try:
            lock_run_folder(run_dir)
            taken = True
        except RunFolderBusy as exc:
            raise RunFolderBusy(
                f"{run_dir}: training in progress (PID {exc.holder}); {writes} would come from "
                "a mid-run checkpoint: wait for the run to end (it writes its own)",
                exc.holder,
            ) from None
        except RunFolderUnwritable:
            pass
    try:
        yield
    finally:
        if taken:
            unlock_run_folder(run_dir)
