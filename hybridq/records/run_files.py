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
import math
import os
import shutil
import tempfile
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
import torch

from hybridq.learning.qlog import pack_table
from hybridq.records.episode_rows import EpisodeRows
from hybridq.records.run_folder import (
    CHECKPOINT,
    RUN_RECORDS,
    TENSORBOARD_DIR,
    CheckpointError,
    lock_run_folder,
)
from hybridq.records.torch_file import torch_file_bytes, write_torch_file

_log = logging.getLogger("hybridq.records.run_files")

# 2: the small state tensors in one (`small_tensors`); 3: the config, the encoder and that
# bundle's layout as JSON text (`JSON_KEYS`): torch.save's pickler calls back into Python for
# each object, 20-30 % of a checkpoint's making. 1 and 2 are read too.
CHECKPOINT_FORMAT = 3
READ_FORMATS = (1, 2, CHECKPOINT_FORMAT)
JSON_KEYS = ("config", "encoder")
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


SPARSE_KEYS = ("q_table", "q_before")  # tables stored as (flat index, value) when mostly zero


class Packed:
    """A value `save_checkpoint` stores as it is (a table already packed by `pack_table`)."""

    def __init__(self, value: torch.Tensor | dict) -> None:
        self.value = value


def _unpack(stored: torch.Tensor | dict, path: Path, key: str) -> torch.Tensor:
    if isinstance(stored, torch.Tensor):
        return stored
    try:
        shape, index, values = stored["shape"], stored["index"], stored["values"]
        table = torch.zeros(int(shape[0]) * int(shape[1]), dtype=values.dtype)
        table[index] = values
        return table.view(int(shape[0]), int(shape[1]))
    except (KeyError, TypeError, IndexError, RuntimeError, ValueError, AttributeError):
        raise CheckpointError(f"{path}: checkpoint's {key} is damaged") from None


class _WriteErrorKeeper:
    """A file's `write`/`flush` that remembers the first OSError: torch.save's zip writer (which
    `write_torch_file` uses past 4 GiB) turns a failed write (a full disk) into a RuntimeError
    that no longer says why."""

    def __init__(self, file: BinaryIO) -> None:
        self.file = file
        self.error: OSError | None = None

    def write(self, data) -> int:
        try:
            return self.file.write(data)
        except OSError as exc:
            self.error = self.error or exc
            raise

    def flush(self) -> None:
        self.file.flush()


SMALL_TENSOR_BYTES = 1 << 20  # tensors up to this size are stored together (`_small_tensors`)


def _small_tensors(payload: dict, views: ByteViews | None = None) -> tuple[dict, dict | None]:
    """`payload` with its small tensors (at most `SMALL_TENSOR_BYTES`; at the top level or in a
    dict there: the world state, RNG states, running returns, a small sparse table's index and
    values) taken out and stored as one byte tensor and its layout: each tensor stored on its
    own costs a record and a callback in the pickle, and a checkpoint holds 15 of them. A dict
    keeps its other entries. `views`: the byte views of tensors seen before, kept there."""
    rest: dict = {}
    items: list[tuple[str, str | None, torch.Tensor]] = []
    for key, value in payload.items():
        if type(value) is dict:
            small, other = [], {}
            for sub, t in value.items():
                if isinstance(t, torch.Tensor) and t.nbytes <= SMALL_TENSOR_BYTES:
                    small.append((key, sub, t))
                else:
                    other[sub] = t
            if not small:
                rest[key] = value
                continue
            if other:
                rest[key] = other
            items += small
        elif isinstance(value, torch.Tensor) and value.nbytes <= SMALL_TENSOR_BYTES:
            items.append((key, None, value))
        else:
            rest[key] = value
    if not items:
        return rest, None
    views = views or ByteViews()
    layout: list[list] = []
    parts: list[np.ndarray] = []
    offset = 0
    for key, sub, t in items:
        data, dtype_name, shape = views(t)
        if offset % 8:  # each tensor at an 8-byte boundary: a view of the bundle reads it
            parts.append(_PADDING[: 8 - offset % 8])
            offset += 8 - offset % 8
        layout.append([key, sub, dtype_name, shape, offset])
        parts.append(data)
        offset += data.size
    # the layout as JSON text: one string in the pickle, not a callback per object
    return rest, {
        "layout": views.layout_text(layout),
        "data": torch.from_numpy(np.concatenate(parts)),
    }


_PADDING = np.zeros(8, dtype=np.uint8)


class ByteViews:
    """Tensors' elements as uint8 numpy views (with their dtype name and shape), made once per
    tensor object: a checkpoint's small tensors are mostly the same objects every time (the
    world state and running returns, written in place), and the torch and numpy calls that
    make a view cost ~20 us a tensor in a run (caches cold after the ticks). A view stays right
    while its tensor's memory stays put (no `resize_`/`set_`: nothing here does that). Also
    the layout's JSON text, made again only when the layout changes."""

    LIMIT = 64  # tensors kept (the new RNG states of every checkpoint fill it, then it restarts)

    def __init__(self) -> None:
        self._views: dict[int, tuple] = {}
        self._layout: tuple[list, str] | None = None

    def __call__(self, t: torch.Tensor) -> tuple[np.ndarray, str, list[int]]:
        hit = self._views.get(id(t))
        if hit is not None and hit[0] is t:  # (the tensor kept alive: its id stays its own)
            return hit[1]
        # as numpy bytes: a tenth of the cost of the same torch calls on small tensors
        data = np.ascontiguousarray(t.detach().numpy()).reshape(-1).view(np.uint8)
        view = (data, _DTYPE_NAMES[t.dtype], list(t.shape))
        if len(self._views) >= self.LIMIT:
            self._views.clear()
        self._views[id(t)] = (t, view)
        return view

    def layout_text(self, layout: list) -> str:
        if self._layout is None or self._layout[0] != layout:
            self._layout = (layout, json.dumps(layout))
        return self._layout[1]


_DTYPE_NAMES = {
    d: str(d).removeprefix("torch.") for d in vars(torch).values() if isinstance(d, torch.dtype)
}


def _restore_small_tensors(payload: dict, path: Path) -> None:
    """Put the tensors `_small_tensors` bundled back under their keys (copies: each its own
    storage, as a loaded tensor would be)."""
    bundle = payload.pop("small_tensors", None)
    if bundle is None:
        return
    try:
        data, layout = bundle["data"], bundle["layout"]
        if isinstance(layout, str):  # format 3 (2: a list)
            layout = json.loads(layout)
        for key, sub, dtype_name, shape, offset in layout:
            dtype = getattr(torch, dtype_name)
            if not isinstance(dtype, torch.dtype):
                raise TypeError(dtype_name)
            n = math.prod(shape) * dtype.itemsize
            if not 0 <= offset <= offset + n <= data.numel():
                raise ValueError("out of range")
            t = data[offset : offset + n].clone().view(dtype).reshape(shape)
            if sub is None:
                payload[key] = t
            else:
                payload.setdefault(key, {})[sub] = t
    except (KeyError, TypeError, ValueError, RuntimeError, AttributeError):
        raise CheckpointError(f"{path}: checkpoint's small_tensors is damaged") from None


def json_text(value: Any) -> Any:
    """`value` as JSON text if it reads back equal (a plain config or encoder description),
    else `value` itself (load_checkpoint takes either)."""
    try:
        text = json.dumps(value)
    except (TypeError, ValueError):
        return value
    return text if json.loads(text) == value else value


def _stored(key: str, value: Any) -> Any:
    """A payload entry as the checkpoint stores it: tables packed, config and encoder as JSON."""
    if isinstance(value, Packed):
        return value.value
    if key in SPARSE_KEYS:
        return pack_table(value)
    if key in JSON_KEYS and not isinstance(value, str):
        return json_text(value)
    return value


def _checkpoint_content(payload: dict, views: ByteViews | None = None) -> dict:
    packed = {k: _stored(k, v) for k, v in payload.items()}
    rest, small = _small_tensors(packed, views)
    content = {"format": CHECKPOINT_FORMAT, **rest}
    if small is not None:
        content["small_tensors"] = small
    return content


def checkpoint_bytes(payload: dict, views: ByteViews | None = None) -> bytes:
    """The checkpoint file `save_checkpoint` writes for `payload`, in memory (`views`: a
    `ByteViews` kept from one checkpoint to the next; the same bytes, made faster)."""
    return torch_file_bytes(_checkpoint_content(payload, views))


def save_checkpoint(path: Path, payload: dict | bytes) -> None:
    """Write the payload (plus the format number) atomically as a file `torch.load` reads
    (`records/torch_file.py`), streamed to disk; the tables of `SPARSE_KEYS` packed
    (`pack_table`) unless given as `Packed`. `bytes`: a payload already made into the file's
    content by `checkpoint_bytes`.

    A failed write raises its OSError (e.g. ENOSPC) and leaves the previous checkpoint whole.
    """
    if isinstance(payload, bytes):
        atomic_write_bytes(path, payload)
        return
    with atomic_open(path) as f:
        out = _WriteErrorKeeper(f)
        try:
            write_torch_file(out, _checkpoint_content(payload))
        except RuntimeError:
            if out.error is not None:
                raise out.error from None
            raise


class CheckpointWriter:
    """`save_checkpoint` on a background thread, so the training loop goes on while a checkpoint
    is written and fsynced (the file appears whole or not at all, as before). One write at a
    time; a checkpoint saved while one is being written waits for it and replaces any other
    still waiting (the latest state wins: the loop never blocks on the disk). The payload must
    not share memory that changes afterwards. A write error is raised by the next `save` or by
    `wait`, which blocks until the last checkpoint is on disk. The thread stays for the next
    checkpoint (starting one per checkpoint cost the loop ~0.4 ms each); it is a daemon: call
    `wait` before the process ends."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._thread: threading.Thread | None = None
        self._pending: tuple | None = None
        self._busy = False  # a write is running
        self._error: BaseException | None = None

    def save(self, path: Path, payload: dict, save=None) -> None:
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
    unreadable (corrupt, truncated, not a torch file) or lacks what a hybridq checkpoint holds.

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
    if not isinstance(payload, dict) or payload.get("format") not in READ_FORMATS:
        raise CheckpointError(f"{path}: not a hybridq checkpoint (format {CHECKPOINT_FORMAT})")
    _restore_small_tensors(payload, path)
    for key in JSON_KEYS:
        if isinstance(payload.get(key), str):  # format 3
            try:
                payload[key] = json.loads(payload[key])
            except ValueError:
                raise CheckpointError(f"{path}: checkpoint's {key} is damaged") from None
    missing = [k for k in CHECKPOINT_KEYS if k not in payload]
    if missing:
        raise CheckpointError(f"{path}: incomplete checkpoint (lacks {', '.join(missing)})")
    for key in SPARSE_KEYS:
        if key in payload:
            payload[key] = _unpack(payload[key], path, key)
    q = payload["q_table"]
    if not (isinstance(q, torch.Tensor) and q.dim() == 2 and q.is_floating_point()):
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
    MAX_TAILS = 1 << 16  # formatted returns kept (`EpisodeRows`)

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
        self._rows = EpisodeRows(self.MAX_TAILS)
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
        self._rows: list[tuple[int, dict[str, float]]] = []  # written at the next flush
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
                self._writer = csv.writer(self._file)
        else:
            self._file = self.path.open("w", newline="")

    def write(self, episodes: int, values: dict[str, float]) -> None:
        """A row of `values` (the first row's keys are the columns), written at `flush`: rows
        formatted together cost the loop a fraction of one formatted per logging point (~35 us
        in a run, the caches cold after the ticks)."""
        if self._fields is None:
            self._fields = list(values)
            self._writer = csv.writer(self._file)
            if self._file.tell() == 0:
                self._writer.writerow(["episodes", *self._fields])
        self._rows.append((episodes, values))

    def _write_rows(self) -> None:
        if not self._rows:
            return
        rows, self._rows = self._rows, []
        fields = self._fields
        self._writer.writerows(
            [episodes, *(f"{values[k]:.6g}" for k in fields)] for episodes, values in rows
        )

    def flush(self) -> None:
        if not self._file.closed:
            self._write_rows()
            self._file.flush()

    def close(self) -> None:
        if not self._file.closed:
            self._write_rows()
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


class TensorBoardLog:
    """Scalars under `tb/`, one point per logging point (x axis: env steps, as CleanRL and SB3),
    written by `EventFile` on this thread (no writer thread, whose wake-ups and flushes cost the
    training loop 1-3 ms a checkpoint on this 2-core machine).

    The points are kept here and written at `flush` (each checkpoint, the end) or once
    `HANDOFF_SECONDS` have passed: all of them in one pass cost the loop a fraction of one
    write per logging point. Each point keeps the wall time it was made at.
    """

    HANDOFF_SECONDS = 5.0

    def __init__(self, run_dir: Path, purge_step: int | None = None) -> None:
        from hybridq.records.event_file import EventFile

        self.log_dir = Path(run_dir) / TENSORBOARD_DIR
        self.file = EventFile(self.log_dir, purge_step=purge_step)
        self._points: list[tuple[int, dict[str, float], float]] = []
        self._handed = time.time()

    def scalars(self, step: int, values: dict[str, float]) -> None:
        """One event holding all of `values` (as `add_scalar` would write each: a float32
        `simple_value` under its tag), not an event per scalar: a tenth of the cost."""
        now = time.time()
        self._points.append((step, values, now))
        if now - self._handed >= self.HANDOFF_SECONDS:
            self._hand_over()
            self.file.flush()

    def _hand_over(self) -> None:
        points, self._points = self._points, []
        self.file.add_scalar_points(points)
        self._handed = time.time()

    def hparams(self, hparams: dict, metrics: dict) -> None:
        """The run's hyperparameters and final metrics for TensorBoard's HPARAMS tab, in a
        second event file of `tb/` (as `SummaryWriter.add_hparams(run_name=".")` writes them)."""
        from hybridq.records.event_file import EventFile, hparams_summaries, scalar_summary

        clean = {
            k: v if isinstance(v, int | float | str | bool) else str(v) for k, v in hparams.items()
        }
        named = {f"hparam/{k}": float(v) for k, v in metrics.items()}
        hp_file = EventFile(self.log_dir)
        try:
            for summary in hparams_summaries(clean, list(named)):
                hp_file.add_summary(summary, None, time.time())
            for k, v in named.items():  # an event each, as add_scalar writes them
                hp_file.add_summary(scalar_summary({k: v}), None, time.time())
        finally:
            hp_file.close()

    def flush(self) -> None:
        self._hand_over()
        self.file.flush()

    def close(self) -> None:
        self._hand_over()
        self.file.close()
