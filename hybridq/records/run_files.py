"""What a run leaves in its folder: TensorBoard events, `episodes.csv`, checkpoints, `eval.json`.

Every file that must never be seen half-written (checkpoint, eval.json) is written to a
temporary file in the same folder and renamed into place.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import logging
import os
import shutil
import tempfile
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, BinaryIO

import torch

from hybridq.records.episode_rows import EpisodeRows
from hybridq.records.run_folder import (
    CHECKPOINT,
    RUN_RECORDS,
    TENSORBOARD_DIR,
    CheckpointError,
    lock_run_folder,
)

_log = logging.getLogger("hybridq.records.run_files")

# 5: a plain dict written by torch.save, its RNG states hybridq's own (`MTState.state_dict`).
# 1-4 (a hand-written torch file, small tensors bundled, JSON text, torch's generator states)
# are refused with what to do.
CHECKPOINT_FORMAT = 6  # 6: the world state holds each env's draw key (stochastic movers)
OLD_FORMATS = (1, 2, 3, 4, 5)
TEMP_SUFFIX = ".tmp"
# What every checkpoint holds (older or foreign files lacking one are refused by load_checkpoint).
CHECKPOINT_KEYS = ("q_table", "encoder", "config", "fingerprint", "episodes_done")


def prepare_run_folder(run_dir: Path, *, resuming: bool) -> None:
    """Make `run_dir` ready for a training run's records: lock it (creating it; a no-op if this
    process holds the lock already), remove the temporary files a killed checkpoint write left
    and, unless `resuming`, the records of an earlier run there."""
    lock_run_folder(run_dir)
    for stale in remove_stale_temp_files(run_dir):
        _log.info("removed %s (left by a killed checkpoint write)", stale.name)
    if not resuming:
        replaced = clear_records(run_dir)
        if replaced:
            _log.warning("%s: replaced the records of an earlier run: %s", run_dir, replaced)


def _current_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_FILE_MODE = 0o666 & ~_current_umask()  # what open() would give; mkstemp makes 0600 files


@contextmanager
def atomic_open(path: Path) -> Iterator[BinaryIO]:
    """A binary file to write that replaces `path` only when the `with` block completes.

    The data goes to a temporary file in `path`'s folder, is fsynced and renamed over `path`:
    a reader (or a run killed at any instant, even with SIGKILL) sees the old file or the new
    one, never a mix. An exception in the block leaves `path` untouched and no temporary file
    (a SIGKILL may leave one: `remove_stale_temp_files` cleans it up on the next resume).
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=TEMP_SUFFIX)
    try:
        with os.fdopen(fd, "wb") as f:
            os.fchmod(f.fileno(), _FILE_MODE)
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    try:  # make the rename itself durable; not every filesystem allows fsync on a folder
        dir_fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)
    except OSError:
        pass


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Replace `path` with `data` atomically (see `atomic_open`)."""
    with atomic_open(path) as f:
        f.write(data)


def clear_records(run_dir: Path) -> list[str]:
    """Delete the records of `RUN_RECORDS` from `run_dir` (a fresh run replacing an old one, so
    that no folder mixes two runs); returns the names removed."""
    removed = []
    for name in RUN_RECORDS:
        p = Path(run_dir) / name
        if p.is_dir():
            shutil.rmtree(p)
        elif p.exists():
            p.unlink()
        else:
            continue
        removed.append(name)
    return removed


def remove_stale_temp_files(run_dir: Path) -> list[Path]:
    """Delete temporary files a killed `atomic_write_bytes` left in `run_dir`; returns them."""
    stale = sorted(Path(run_dir).glob(f".*{TEMP_SUFFIX}"))
    for p in stale:
        p.unlink(missing_ok=True)
    return stale


def write_json(path: Path, obj: Any) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=True) + "\n").encode())


def _unpack(stored: torch.Tensor | dict, path: Path, key: str) -> torch.Tensor:
    """A table as `pack_table` stored it (dense, or its nonzero entries) made whole again;
    `CheckpointError` if the entries do not fit the table's shape."""
    if isinstance(stored, torch.Tensor):
        return stored
    try:
        rows, cols = (int(n) for n in stored["shape"])
        index, values = stored["index"], stored["values"]
        if (
            index.dtype != torch.int64
            or index.dim() != 1
            or values.shape != index.shape
            or not values.is_floating_point()
            or min(rows, cols) < 0
        ):
            raise ValueError("not a table's entries")
        if index.numel() and not 0 <= int(index.min()) <= int(index.max()) < rows * cols:
            raise ValueError("an index outside the table")
        table = torch.zeros(rows * cols, dtype=values.dtype)
        table[index] = values
        return table.view(rows, cols)
    except (KeyError, TypeError, IndexError, RuntimeError, ValueError, AttributeError):
        raise CheckpointError(f"{path}: checkpoint's {key} is damaged") from None


def checkpoint_bytes(payload: dict) -> bytes:
    """The checkpoint file of `payload` (plus the format number), made by `torch.save`: a dict
    of tensors and plain values, its `q_table` as `pack_table` gives it."""
    buf = io.BytesIO()
    torch.save({"format": CHECKPOINT_FORMAT, **payload}, buf)
    return buf.getvalue()


def save_checkpoint(path: Path, payload: dict | bytes) -> None:
    """Write the checkpoint of `payload` (or its `checkpoint_bytes`) atomically. A failed write
    raises its OSError (e.g. ENOSPC) and leaves the previous checkpoint whole."""
    atomic_write_bytes(path, payload if isinstance(payload, bytes) else checkpoint_bytes(payload))


class CheckpointWriter:
    """`save_checkpoint` on a background thread, so the training loop goes on while a checkpoint
    is written and fsynced (the file appears whole or not at all). Pays: written in the loop,
    the checkpoints cost a 300k-episode generated run 4.8 % of its training time (58 of them).
    One write at a time; a checkpoint saved while one is being written waits for it and
    replaces any other still waiting (the latest state wins). A write error is raised by the
    next `save` or by `wait`, which blocks until the last checkpoint is on disk. The thread is a
    daemon: call `wait` before the process ends."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._thread: threading.Thread | None = None
        self._pending: tuple | None = None
        self._busy = False  # a write is running
        self._error: BaseException | None = None

    def save(self, path: Path, payload: bytes, save=None) -> None:
        """Write `payload` to `path` with `save` (default `save_checkpoint`)."""
        self._raise_error()
        job = (path, payload, save_checkpoint if save is None else save)
        with self._cond:
            self._pending = job
            if self._thread is None:
                self._thread = threading.Thread(
                    target=self._run, name="hybridq-checkpoint", daemon=True
                )
                self._thread.start()
            self._cond.notify_all()

    def _run(self) -> None:
        while True:
            with self._cond:
                while self._pending is None:
                    self._cond.wait()
                job, self._pending = self._pending, None
                if self._error is not None:  # not written over an error not yet reported
                    self._cond.notify_all()
                    continue
                self._busy = True
            path, payload, save = job
            try:
                save(path, payload)
            except BaseException as exc:  # handed to the next save() or wait()
                self._error = exc
            finally:
                with self._cond:
                    self._busy = False
                    self._cond.notify_all()

    def _raise_error(self) -> None:
        error, self._error = self._error, None
        if error is not None:
            raise error

    def wait(self, *, raise_error: bool = True) -> None:
        with self._cond:
            while self._pending is not None or self._busy:
                self._cond.wait()
        if raise_error:
            self._raise_error()
        else:
            self._error = None


def load_checkpoint(path: Path) -> dict:
    """The checkpoint of a run folder (or a checkpoint file); `CheckpointError` if it is missing,
    unreadable (corrupt, truncated, not a torch file), of another format or lacks what a hybridq
    checkpoint holds.

    Loaded with `weights_only=True`: a checkpoint is tensors and plain containers, so a foreign
    pickle cannot run code here.
    """
    path = Path(path)
    if path.is_dir():
        path = path / CHECKPOINT
        if not path.is_file():
            raise CheckpointError(
                f"{path.parent}: no checkpoint in this run folder (expected {CHECKPOINT}; a run "
                "writes its first one after checkpoint_every episodes and checkpoint_min_seconds "
                "of training)"
            )
    elif not path.exists():
        raise CheckpointError(f"{path}: no such run folder or checkpoint file")
    elif not path.is_file():
        raise CheckpointError(f"{path}: not a run folder or checkpoint file")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for truncated/corrupt files
        raise CheckpointError(
            f"{path}: corrupt or truncated checkpoint ({type(exc).__name__}); it cannot be "
            "resumed or evaluated: start the run again"
        ) from None
    found = payload.get("format") if isinstance(payload, dict) else None
    if found in OLD_FORMATS:
        raise CheckpointError(
            f"{path}: checkpoint format {found} (written by an earlier hybridq) is no longer read; "
            "train the run again, or evaluate it with the hybridq that wrote it"
        )
    if found != CHECKPOINT_FORMAT:
        what = "no format number" if found is None else f"format {found!r}"
        raise CheckpointError(
            f"{path}: not a hybridq checkpoint ({what}; this hybridq reads format "
            f"{CHECKPOINT_FORMAT})"
        )
    missing = [k for k in CHECKPOINT_KEYS if k not in payload]
    if missing:
        raise CheckpointError(f"{path}: incomplete checkpoint (lacks {', '.join(missing)})")
    payload["q_table"] = _unpack(payload["q_table"], path, "q_table")
    best = payload.get("best_table")  # (learning/best_table.py; none in older checkpoints)
    if isinstance(best, dict) and "values" in best:
        best["values"] = _unpack(best["values"], path, "best_table")
    q = payload["q_table"]
    if not (q.dim() == 2 and q.is_floating_point()):
        raise CheckpointError(f"{path}: checkpoint's q_table is not a 2-D float tensor")
    return payload


def check_checkpoint_fits(
    ckpt: dict, encoder, fingerprint: str, num_actions: int, where: str | Path
) -> None:
    """Raise `CheckpointError` unless `ckpt` was made for this state encoder, action set and map.

    `encoder` is a `hybridq.learning.encoding.StateEncoder` (compared through its `describe()`),
    `fingerprint` the `scenario_fingerprint` of the scenarios the run builds now.
    """
    saved = ckpt["encoder"]
    now = encoder.describe()
    if not isinstance(saved, dict) or (
        list(saved.get("features", ())),
        list(saved.get("radices", ())),
    ) != (now["features"], now["radices"]):
        have = saved.get("features") if isinstance(saved, dict) else saved
        raise CheckpointError(
            f"{where}: checkpoint has another state encoder (features {have}, radices "
            f"{saved.get('radices') if isinstance(saved, dict) else '?'}; this config: features "
            f"{now['features']}, radices {now['radices']})"
        )
    shape = tuple(ckpt["q_table"].shape)
    if shape != (now["num_states"], num_actions):
        raise CheckpointError(
            f"{where}: checkpoint's Q-table is {shape[0]} x {shape[1]}, this config needs "
            f"{now['num_states']} x {num_actions} (states x actions)"
        )
    if ckpt["fingerprint"] != fingerprint:
        raise CheckpointError(
            f"{where}: checkpoint was trained on another map (start, goal, obstacles or movers "
            "differ; was the map file or env config changed?)"
        )


def scenario_fingerprint(scenarios) -> str:
    """A hash of the maps, starts, goals and movers, to refuse a checkpoint from another world."""
    h = hashlib.sha256()
    for s in scenarios:
        h.update(s.blocked.tobytes())
        h.update(repr((s.blocked.shape, s.start, s.goal, s.movers, s.start_heading)).encode())
    return h.hexdigest()[:16]


def _csv_bytes(rows) -> bytes:
    buf = io.StringIO(newline="")
    csv.writer(buf).writerows(rows)
    return buf.getvalue().encode()


def _int_or_none(row: list[str]) -> int | None:
    try:
        return int(row[0])
    except (IndexError, ValueError):
        return None


class EpisodeLog:
    """`episodes.csv`: one row per completed episode (index, return, steps, outcome)."""

    FIELDS = ("episode", "return", "steps", "outcome")

    def __init__(self, path: Path, keep_rows: int | None = None) -> None:
        self.path = Path(path)
        if keep_rows and not self.path.exists():
            _log.warning(
                "%s is missing, but the checkpoint is at episode %d: the file restarts there "
                "(the rows of episodes 0..%d are lost)", self.path, keep_rows, keep_rows - 1,
            )  # fmt: skip
        if keep_rows is not None and self.path.exists():
            # Resuming: drop rows written after the checkpoint we continue from.
            # (a killed run may have left a partial last line: it is past keep_rows, so dropped)
            with self.path.open(newline="") as f:
                rows = list(csv.reader(f))[: keep_rows + 1]
            if len(rows) < keep_rows + 1:
                _log.warning(
                    "%s: %d episode rows, but the checkpoint is at episode %d; the file misses "
                    "rows", self.path, max(len(rows) - 1, 0), keep_rows,
                )  # fmt: skip
            atomic_write_bytes(self.path, _csv_bytes(rows))
        new = not self.path.exists() or self.path.stat().st_size == 0
        self._file = self.path.open("ab")
        self._rows = EpisodeRows()
        if new:
            self._file.write(_csv_bytes([self.FIELDS]))

    def write(self, first_index: int, returns, steps, outcomes) -> None:
        """The rows of episodes `first_index, ...` (arrays or lists of returns, steps and
        outcomes), as csv.writer writes `[index, f"{return:.6g}", steps, outcome name]`."""
        self._file.write(self._rows.rows(first_index, returns, steps, outcomes))

    def flush(self) -> None:
        if not self._file.closed:
            self._file.flush()

    def close(self) -> None:
        self._file.close()


class CurveLog:
    """`curves.csv`: the logged scalars per logging point (x: episodes completed)."""

    def __init__(self, path: Path, resume_at: int | None = None) -> None:
        self.path = Path(path)
        self._fields: list[str] | None = None
        if resume_at and not self.path.exists():
            _log.warning(
                "%s is missing, but the checkpoint is at episode %d: the file restarts there",
                self.path, resume_at,
            )  # fmt: skip
        if resume_at is not None and self.path.exists():
            # Resuming: keep the header and the complete rows up to the checkpoint's episode.
            with self.path.open(newline="") as f:
                header, *rows = list(csv.reader(f)) or [[]]
            keep = [
                r
                for r in rows
                if len(r) == len(header) and (n := _int_or_none(r)) is not None and n <= resume_at
            ]
            atomic_write_bytes(self.path, _csv_bytes([header, *keep] if header else []))
            self._file = self.path.open("a", newline="")
            if header:
                self._fields = header[1:]
        else:
            self._file = self.path.open("w", newline="")
        self._writer = csv.writer(self._file)

    def write(self, episodes: int, values: dict[str, float]) -> None:
        """A row of `values` (the first row's keys are the columns)."""
        if self._fields is None:
            self._fields = list(values)
            if self._file.tell() == 0:
                self._writer.writerow(["episodes", *self._fields])
        self._writer.writerow([episodes, *(f"{values[k]:.6g}" for k in self._fields)])

    def flush(self) -> None:
        if not self._file.closed:
            self._file.flush()

    def close(self) -> None:
        self._file.close()


def read_curves(path: Path) -> dict[str, list[float]]:
    """`curves.csv` as columns (floats; `episodes` as ints)."""
    with Path(path).open(newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return {}
    return {k: [int(r[k]) if k == "episodes" else float(r[k]) for r in rows] for k in rows[0]}


def read_episodes(path: Path) -> dict[str, list]:
    """`episodes.csv` as columns."""
    cols: dict[str, list] = {"episode": [], "return": [], "steps": [], "outcome": []}
    with Path(path).open(newline="") as f:
        for row in csv.DictReader(f):
            cols["episode"].append(int(row["episode"]))
            cols["return"].append(float(row["return"]))
            cols["steps"].append(int(row["steps"]))
            cols["outcome"].append(row["outcome"])
    return cols


def trim_events(log_dir: Path, purge_step: int) -> None:
    """Drop the summaries at `purge_step` and later from the event files in `log_dir` (a run
    killed after its checkpoint logged them; the resumed run logs them again), each file
    rewritten atomically: one point per step for every reader, not only TensorBoard's loader
    (which the `purge_step` of the resumed run's writer tells to hide them)."""
    from tensorboard.backend.event_processing.event_file_loader import RawEventFileLoader
    from tensorboard.compat.proto.event_pb2 import Event
    from tensorboard.summary.writer.record_writer import RecordWriter

    for path in sorted(Path(log_dir).glob("events.out.tfevents.*")):
        records = list(RawEventFileLoader(str(path)).Load())
        kept = [r for r in records if _kept(Event.FromString(r), purge_step)]
        if len(kept) < len(records) or path.stat().st_size > sum(len(r) + 16 for r in kept):
            with atomic_open(path) as f:
                writer = RecordWriter(f)
                for record in kept:
                    writer.write(record)


def _kept(event, purge_step: int) -> bool:
    return not event.HasField("summary") or event.step < purge_step


class TensorBoardLog:
    """Scalars under `tb/`, one point per logging point (x axis: env steps, as CleanRL and SB3),
    through `torch.utils.tensorboard.SummaryWriter`. The points are kept here and handed to the
    writer at `flush` (each checkpoint, the end) or once `HANDOFF_SECONDS` have passed, since
    waking the writer's thread for each point stalls the loop on the GIL (docs/performance.md).
    Each point keeps its wall time.
    `purge_step`: a resumed run's first step; the points a killed run logged from it on are
    removed from the files (`trim_events`)."""

    HANDOFF_SECONDS = 5.0

    def __init__(self, run_dir: Path, purge_step: int | None = None) -> None:
        from torch.utils.tensorboard import SummaryWriter

        self.log_dir = Path(run_dir) / TENSORBOARD_DIR
        if purge_step is not None and self.log_dir.is_dir():
            trim_events(self.log_dir, purge_step)
        # (a queue the points of one handoff fit in: a full one makes the loop wait)
        self.writer = SummaryWriter(str(self.log_dir), purge_step=purge_step, max_queue=1 << 16)
        self._points: list[tuple[int, dict[str, float], float]] = []
        self._handed = time.time()

    def scalars(self, step: int, values: dict[str, float]) -> None:
        """`values` at `step`: one event, each scalar as `add_scalar` writes it (a float32
        `simple_value` under its tag)."""
        now = time.time()
        self._points.append((step, values, now))
        if now - self._handed >= self.HANDOFF_SECONDS:
            self.flush()

    def _hand_over(self) -> None:
        from tensorboard.compat.proto.summary_pb2 import Summary

        points, self._points = self._points, []
        for step, values, wall in points:
            tags = [Summary.Value(tag=k, simple_value=float(v)) for k, v in values.items()]
            self.writer.file_writer.add_summary(Summary(value=tags), step, wall)
        self._handed = time.time()

    def hparams(self, hparams: dict, metrics: dict) -> None:
        """The run's hyperparameters and final metrics for TensorBoard's HPARAMS tab, in a
        second event file of `tb/`."""
        clean = {
            k: v if isinstance(v, int | float | str | bool) else str(v) for k, v in hparams.items()
        }
        named = {f"hparam/{k}": float(v) for k, v in metrics.items()}
        self.writer.add_hparams(clean, named, run_name=".")

    def flush(self) -> None:
        self._hand_over()
        self.writer.flush()

    def close(self) -> None:
        self._hand_over()
        self.writer.close()
