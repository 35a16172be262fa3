"""What a run leaves in its folder: TensorBoard events, `episodes.csv`, checkpoints, `eval.json`.

Every file that must never be seen half-written (checkpoint, eval.json) is written to a
temporary file in the same folder and renamed into place.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import os
import tempfile
from pathlib import Path
from typing import Any

import torch

from hybridq.outcomes import OUTCOME_NAMES

CHECKPOINT = "q_table.pt"
EPISODES_CSV = "episodes.csv"
EVAL_JSON = "eval.json"
CURVES_CSV = "curves.csv"  # the TensorBoard scalars, one row per logging point
ROUTE_JSON = "route.json"  # one greedy evaluation episode, tick by tick (env 0)
CHECKPOINT_FORMAT = 1


class CheckpointError(RuntimeError):
    """A checkpoint that is missing, unreadable, or does not fit the run."""


def atomic_write_bytes(path: Path, data: bytes) -> None:
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_json(path: Path, obj: Any) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=True) + "\n").encode())


def save_checkpoint(path: Path, payload: dict) -> None:
    buf = io.BytesIO()
    torch.save({"format": CHECKPOINT_FORMAT, **payload}, buf)
    atomic_write_bytes(path, buf.getvalue())


def load_checkpoint(path: Path) -> dict:
    path = Path(path)
    if path.is_dir():
        path = path / CHECKPOINT
    if not path.is_file():
        raise CheckpointError(f"{path}: no checkpoint (expected {CHECKPOINT} in the run folder)")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # torch raises many types for truncated/corrupt files
        raise CheckpointError(
            f"{path}: corrupt or truncated checkpoint ({type(exc).__name__})"
        ) from None
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path}: not a hybridq checkpoint (format {CHECKPOINT_FORMAT})")
    return payload


def scenario_fingerprint(scenarios) -> str:
    """A hash of the maps, starts, goals and movers, to refuse a checkpoint from another world."""
    h = hashlib.sha256()
    for s in scenarios:
        h.update(s.blocked.tobytes())
        h.update(repr((s.blocked.shape, s.start, s.goal, s.movers, s.start_heading)).encode())
    return h.hexdigest()[:16]


class EpisodeLog:
    """`episodes.csv`: one row per completed episode (index, return, steps, outcome)."""

    FIELDS = ("episode", "return", "steps", "outcome")

    def __init__(self, path: Path, keep_rows: int | None = None) -> None:
        self.path = Path(path)
        if keep_rows is not None and self.path.exists():
            # Resuming: drop rows written after the checkpoint we continue from.
            with self.path.open(newline="") as f:
                rows = list(csv.reader(f))[: keep_rows + 1]
            with self.path.open("w", newline="") as f:
                csv.writer(f).writerows(rows)
        new = not self.path.exists() or self.path.stat().st_size == 0
        self._file = self.path.open("a", newline="")
        self._writer = csv.writer(self._file)
        if new:
            self._writer.writerow(self.FIELDS)

    def write(self, first_index: int, returns, steps, outcomes) -> None:
        for k, (r, n, o) in enumerate(zip(returns, steps, outcomes, strict=True)):
            self._writer.writerow((first_index + k, f"{r:.6g}", n, OUTCOME_NAMES[o]))

    def flush(self) -> None:
        self._file.flush()

    def close(self) -> None:
        self._file.close()


class CurveLog:
    """`curves.csv`: the logged scalars per logging point (x: episodes completed)."""

    def __init__(self, path: Path, resume_at: int | None = None) -> None:
        self.path = Path(path)
        self._fields: list[str] | None = None
        if resume_at is not None and self.path.exists():
            with self.path.open(newline="") as f:
                rows = [r for r in csv.DictReader(f) if int(r["episodes"]) <= resume_at]
            self.path.unlink()
            self._file = self.path.open("a", newline="")
            for r in rows:
                self.write(int(r.pop("episodes")), {k: float(v) for k, v in r.items()})
        else:
            self._file = self.path.open("w", newline="")

    def write(self, episodes: int, values: dict[str, float]) -> None:
        if self._fields is None:
            self._fields = list(values)
            self._writer = csv.writer(self._file)
            if self._file.tell() == 0:
                self._writer.writerow(["episodes", *self._fields])
        self._writer.writerow([episodes, *(f"{values[k]:.6g}" for k in self._fields)])

    def flush(self) -> None:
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


class TensorBoardLog:
    """Scalars under `tb/`, one point per batch of completed episodes (x axis: episodes)."""

    def __init__(self, run_dir: Path, purge_step: int | None = None) -> None:
        from torch.utils.tensorboard import SummaryWriter

        self.writer = SummaryWriter(str(Path(run_dir) / "tb"), purge_step=purge_step)

    def scalars(self, step: int, values: dict[str, float]) -> None:
        for k, v in values.items():
            self.writer.add_scalar(k, v, step)

    def hparams(self, hparams: dict, metrics: dict) -> None:
        clean = {
            k: v if isinstance(v, int | float | str | bool) else str(v) for k, v in hparams.items()
        }
        self.writer.add_hparams(clean, {f"hparam/{k}": v for k, v in metrics.items()}, run_name=".")

    def close(self) -> None:
        self.writer.flush()
        self.writer.close()
