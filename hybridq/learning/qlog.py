"""The Q-table entries training wrote, for what needs only those entries.

A training tick writes at most one entry per env, so between two logging points (or two
checkpoints) a run touches a few thousand entries of a table that can hold 40M (corridor20:
150 MiB). `WriteLog` collects the flat indices the ticks wrote (the fused kernel writes them
straight into its buffer; -1: the env did not learn); its two readers look at those entries only:

- `QChange`, the Q-change curve (`train/q_delta`, SPEC 8): mean |Q_now - Q_before| over the
  whole table since the last logging point. Only written entries can differ, so the sum runs over
  them: in float64, in ascending index order, one addition at a time. An entry written back to
  its old value adds exactly 0, so the figure is the same whichever superset of the changed
  entries is summed (the whole table after a resume from an old checkpoint, or after the log
  overflowed): a resumed run logs the same numbers as an uninterrupted one.
- `PackedTable`, the checkpoint's form of the table (`pack_table`: its nonzero entries when
  that is smaller), kept up to date from the written entries instead of scanning the table at
  every checkpoint; with the finite check of the entries written since the last checkpoint.

`TableWatch` hands each drained batch of written entries to both readers.

Both fall back to the whole table when the log is unknown (`None`): more entries than `limit`
were written (a long window on a small table), or the state before the window is not known.
"""

from __future__ import annotations

import numpy as np
import torch

from hybridq.learning.qtable import lazy_zeros

_CHUNK_TICKS = 64  # ticks per buffer chunk


def pack_table(table: torch.Tensor, index: torch.Tensor | None = None) -> torch.Tensor | dict:
    """A mostly-zero table as its nonzero entries (`index`: their sorted flat indices; None:
    found here): a 6.5M-state corridor table is 157 MB dense but a few MB sparse, and a
    checkpoint holds it every `checkpoint_every` episodes. Dense when that is smaller."""
    flat = table.reshape(-1)
    if index is None:
        index = flat.nonzero().squeeze(1)
    if index.numel() * 3 > flat.numel():  # int64 index + float32 value: dense is smaller
        return table
    values = torch.from_numpy(flat.numpy()[index.numpy()])  # a copy (numpy: faster here)
    return {"shape": list(table.shape), "index": index, "values": values}


def _distinct(x: np.ndarray, kind: str = "quicksort") -> np.ndarray:
    """The sorted distinct values of `x`. By sort and compare: numpy 2's `np.unique` hashes,
    10x slower on a few thousand indices (130 us against 13 us), and `np.union1d` calls it."""
    s = np.sort(x, kind=kind)
    if len(s) < 2:
        return s
    keep = np.empty(len(s), dtype=bool)
    keep[0] = True
    np.not_equal(s[1:], s[:-1], out=keep[1:])
    return s[keep]


def _union(a: np.ndarray | None, b: np.ndarray | None) -> np.ndarray | None:
    """Union of two sorted distinct index arrays (None: unknown, all entries)."""
    if a is None or b is None:
        return None
    if not len(a):
        return b
    return _distinct(np.concatenate([a, b]), kind="stable")  # two sorted runs: a merge


def _isin_sorted(a: np.ndarray, sorted_b: np.ndarray) -> np.ndarray:
    """`np.isin(a, sorted_b)` for a sorted `sorted_b`, by binary search."""
    if not len(sorted_b):
        return np.zeros(len(a), dtype=bool)
    pos = np.minimum(np.searchsorted(sorted_b, a), len(sorted_b) - 1)
    return sorted_b[pos] == a


class WriteLog:
    """Flat indices of the table entries the training ticks wrote, since the last `drain`.

    `slot()` is the int64 `[num_envs]` array the next tick writes its indices into (-1: none);
    `drain()` returns the sorted distinct indices written since the last drain, or None if they
    were more than `limit` (then every entry may have changed).
    """

    def __init__(self, num_envs: int, limit: int) -> None:
        self.num_envs = int(num_envs)
        self.limit = int(limit)
        self._chunk = np.empty(_CHUNK_TICKS * self.num_envs, dtype=np.int64)
        self._used = 0  # slots handed out of the current chunk
        self._done: np.ndarray | None = np.empty(0, dtype=np.int64)  # compacted: sorted distinct

    def slot(self) -> np.ndarray:
        B = self.num_envs
        if self._used == _CHUNK_TICKS:
            self._compact()
        s = self._chunk[self._used * B : (self._used + 1) * B]
        self._used += 1
        return s

    def _compact(self) -> None:
        if self._done is not None and self._used:
            raw = self._chunk[: self._used * self.num_envs]
            self._done = _union(self._done, _distinct(raw[raw >= 0]))
            if len(self._done) > self.limit:
                self._done = None  # overflow: every entry may have changed
        self._used = 0

    def drain(self) -> np.ndarray | None:
        self._compact()
        out, self._done = self._done, np.empty(0, dtype=np.int64)
        return out


class QChange:
    """`train/q_delta`: mean |Q_now - Q_before| over the table, Q_before = the table at the
    previous logging point (`measure` moves it on). `pending`: the entries written since then
    (None: unknown, the whole table is compared)."""

    def __init__(
        self, values: torch.Tensor, before: torch.Tensor | None = None, *, zero: bool = False
    ) -> None:
        """`zero`: `values` is the all-zero table of a fresh run, so Q_before is zeros that need
        no copy (pages mapped only where written, `lazy_zeros`)."""
        self.values = values  # the live [S, A] table
        self.numel = values.numel()
        if zero:
            self.before = lazy_zeros(self.numel, values.dtype).view_as(values)
        else:
            self.before = (values if before is None else before).clone()
        self.pending: np.ndarray | None = np.empty(0, dtype=np.int64)
        if before is not None:
            self.pending = None

    def _now(self) -> np.ndarray:
        return self.values.reshape(-1).numpy()

    def add(self, written: np.ndarray | None) -> None:
        self.pending = _union(self.pending, written)

    def measure(self) -> float:
        now, before = self._now(), self.before.reshape(-1).numpy()
        idx = self.pending
        if idx is None:
            idx = np.flatnonzero(now != before)
        new = now[idx]
        d = np.abs(new.astype(np.float64) - before[idx].astype(np.float64))
        total = float(np.cumsum(d)[-1]) if len(d) else 0.0  # cumsum: one addition at a time
        before[idx] = new
        self.pending = np.empty(0, dtype=np.int64)
        return total / self.numel

    def state(self) -> dict:
        """For a checkpoint: Q_before as the entries where it may differ from the table."""
        if self.pending is None:
            return {"q_before": self.before.clone()}
        idx = self.pending
        return {
            "q_before_entries": {
                "index": torch.from_numpy(idx.copy()),
                "values": torch.from_numpy(self.before.reshape(-1).numpy()[idx].copy()),
            }
        }

    @classmethod
    def from_checkpoint(cls, values: torch.Tensor, ckpt: dict) -> QChange:
        """The Q-change of a resumed run (`values` already holds the checkpoint's table)."""
        entries = ckpt.get("q_before_entries")
        if entries is not None:
            q = cls(values)
            idx = entries["index"].numpy().astype(np.int64)
            q.before.reshape(-1)[entries["index"]] = entries["values"].to(values.dtype)
            q.pending = idx
            return q
        before = ckpt.get("q_before")
        if before is None:  # an early checkpoint without one: the run started from zeros
            before = torch.zeros_like(values)
        return cls(values, before.to(values.dtype))


class PackedTable:
    """`pack_table` of the live table, refreshed from the entries written since the last
    `pack` (`add`), so a checkpoint does not scan the whole table."""

    def __init__(self, values: torch.Tensor, *, zero: bool) -> None:
        """`zero`: the table is all zero now (a fresh run); else the first `pack` scans it."""
        self.values = values
        # sorted indices of the nonzero entries and the entries written since the last pack
        # (None: unknown)
        empty = np.empty(0, dtype=np.int64)
        self.nonzero: np.ndarray | None = empty if zero else None
        self.pending: np.ndarray | None = empty if zero else None

    def add(self, written: np.ndarray | None) -> None:
        if self.nonzero is not None:
            self.pending = _union(self.pending, written)

    def pack(self) -> tuple[torch.Tensor | dict, bool]:
        """The packed table and whether the entries written since the last pack are finite (all
        entries, the first time or after an overflow)."""
        flat = self.values.reshape(-1)
        now = flat.numpy()
        if self.nonzero is None or self.pending is None:
            finite = bool(np.isfinite(now).all())
            index = np.flatnonzero(now)
        else:  # only the written entries can have become zero or nonzero
            pending, nonzero = self.pending, self.nonzero
            written = now[pending]
            finite = bool(np.isfinite(written).all())
            known = _isin_sorted(pending, nonzero)
            zeroed = pending[known & (written == 0)]
            if len(zeroed):
                nonzero = nonzero[~_isin_sorted(nonzero, zeroed)]
            index = np.concatenate([nonzero, pending[~known & (written != 0)]])
            index.sort(kind="stable")  # two sorted runs: a merge
        self.nonzero, self.pending = index, np.empty(0, dtype=np.int64)
        return pack_table(self.values, torch.from_numpy(index)), finite


class TableWatch:
    """The two readers of a training loop's `WriteLog`: the Q-change curve (`q_delta`) and the
    checkpoint's packed table (`pack`); each call first hands them the entries written since."""

    def __init__(self, writes: WriteLog | None, q_change: QChange, packed: PackedTable) -> None:
        """`writes` None: no log, every call compares the whole table."""
        self.writes, self.q_change, self.packed = writes, q_change, packed

    @classmethod
    def fresh(cls, writes: WriteLog | None, values: torch.Tensor) -> TableWatch:
        """For a run that starts from the all-zero table `values`."""
        return cls(writes, QChange(values, zero=True), PackedTable(values, zero=True))

    @classmethod
    def resumed(cls, writes: WriteLog | None, values: torch.Tensor, ckpt: dict) -> TableWatch:
        """For a run resumed from `ckpt` (`values` already holds its table); raises what
        `QChange.from_checkpoint` raises on a damaged `q_before`."""
        return cls(writes, QChange.from_checkpoint(values, ckpt), PackedTable(values, zero=False))

    def _drain(self) -> None:
        written = None if self.writes is None else self.writes.drain()  # None: compare all
        self.q_change.add(written)
        self.packed.add(written)

    def q_delta(self) -> float:
        """`QChange.measure`: the Q-change since the last call."""
        self._drain()
        return self.q_change.measure()

    def pack(self) -> tuple[torch.Tensor | dict, bool]:
        """`PackedTable.pack`: the packed table and whether the entries written are finite."""
        self._drain()
        return self.packed.pack()

    def state(self) -> dict:
        """For a checkpoint: `QChange.state` (the packed table is rebuilt from the table)."""
        return self.q_change.state()


__all__ = ["PackedTable", "QChange", "TableWatch", "WriteLog", "pack_table"]
