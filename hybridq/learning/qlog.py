"""The Q-table entries training wrote, for what needs only those entries.

A training tick writes at most one entry per env, so between two logging points (or two
checkpoints) a run touches a few thousand entries of a table that can hold 40M (corridor20:
150 MiB). `WriteLog` collects the flat indices the ticks wrote (-1: the env did not learn), each
with the value it held before that tick wrote it (the fused kernel writes both straight into its
buffers); its two readers look at those entries only:

- `QChange`, the Q-change curve (`train/q_delta`, SPEC 8): mean |Q_now - Q_before| over the
  whole table since the last logging point. Only written entries can differ, and Q_before of
  each is the value before its first write since that point, so neither a copy of the table nor
  a look at the rest of it is needed. The sum runs over the written entries in float64, in
  ascending index order, one addition at a time. An entry written back to its old value adds
  exactly 0, so the figure is the same whichever superset of the changed entries is summed (the
  whole table when there is no log: a small table, or the first window after a resume from a
  checkpoint with a whole Q_before): a resumed run logs the same numbers as an uninterrupted one.
- `PackedTable`, the checkpoint's form of the table (`pack_table`: its nonzero entries when
  that is smaller), kept up to date from the written entries instead of scanning the table at
  every checkpoint; with the finite check of the entries written since the last checkpoint.

`TableWatch` hands each drained batch of written entries to both readers; without a log (None)
both compare or scan the whole table.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from hybridq.learning.qtable import numpy_dtype
from hybridq.world.kernels import jit

_CHUNK_TICKS = 64  # ticks per buffer chunk


def nonzero_index(flat: np.ndarray) -> np.ndarray:
    """The flat indices of the nonzero entries (numpy's nonzero of a bool mask)."""
    return np.flatnonzero(flat != 0)


def pack_table(table: torch.Tensor, index: torch.Tensor | None = None) -> torch.Tensor | dict:
    """A mostly-zero table as its nonzero entries (`index`: their sorted flat indices; None:
    found here), dense when that is smaller. Pays: corridor20's regions table checkpoints as
    0.2 MB in ~12 ms, dense as 157 MB in ~0.9 s (a default run trains ~1 s)."""
    flat = table.reshape(-1).numpy()
    return _packed(table, flat, nonzero_index(flat) if index is None else index.numpy())


def _packed(
    table: torch.Tensor, flat: np.ndarray, index: np.ndarray, values: np.ndarray | None = None
) -> torch.Tensor | dict:
    """`pack_table` of `table` (`flat`: its memory as numpy) with its nonzero entries `index`
    (`values`: theirs, if known)."""
    if index.size * 3 > flat.size:  # int64 index + float32 value: dense is smaller
        return table
    if values is None:
        values = flat[index]  # a copy
    return {
        "shape": list(table.shape), "index": torch.from_numpy(index),
        "values": torch.from_numpy(values),
    }  # fmt: skip


def _runs_start(s: np.ndarray) -> np.ndarray:
    """Where each run of equal values of the sorted `s` starts (a bool mask)."""
    keep = np.empty(len(s), dtype=bool)
    if len(s):
        keep[0] = True
        np.not_equal(s[1:], s[:-1], out=keep[1:])
    return keep


def _union(a: np.ndarray | None, b: np.ndarray | None) -> np.ndarray | None:
    """Union of two sorted distinct index arrays (None: unknown, all entries)."""
    if a is None or b is None:
        return None
    if not len(a):
        return b
    out = np.empty(len(a) + len(b), dtype=np.int64)
    return out[: _merge_distinct(a, b, out)]


@jit
def _merge_distinct(a: np.ndarray, b: np.ndarray, out: np.ndarray) -> int:
    """Merge the sorted distinct `a` and `b` into `out` (sorted, distinct); returns its length,
    in one linear pass."""
    i = j = m = 0
    while i < a.size and j < b.size:
        x, y = a[i], b[j]
        out[m] = min(x, y)
        i += x <= y
        j += y <= x
        m += 1
    while i < a.size:
        out[m] = a[i]
        i += 1
        m += 1
    while j < b.size:
        out[m] = b[j]
        j += 1
        m += 1
    return m


@jit
def _changed_sum(now: np.ndarray, before: np.ndarray, copy_back: bool) -> float:
    """Sum of |now - before| in float64 over the entries that differ, in ascending index order,
    one addition at a time (as the cumsum over the changed entries); `copy_back`: `before`
    takes the new values. One pass over a whole small table."""
    total = 0.0
    for i in range(now.size):
        a = now[i]
        b = before[i]
        if a != b:
            total += abs(np.float64(a) - np.float64(b))
            if copy_back:
                before[i] = a
    return total


_BITS = {4: np.uint32, 8: np.uint64}  # a table entry's bits, by its size


@jit
def _differing(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The indices where `a` and `b` (the same size) differ, ascending."""
    out = np.empty(a.size, dtype=np.int64)
    m = 0
    for i in range(a.size):
        if a[i] != b[i]:
            out[m] = i
            m += 1
    return out[:m].copy()


@jit
def _written_change(now: np.ndarray, index: np.ndarray, before: np.ndarray) -> float:
    """Sum of |now[index[k]] - before[k]| in float64, in the order of `index` (ascending), one
    addition at a time: what numpy's gather, subtract, abs and cumsum gave, in one pass."""
    total = 0.0
    for k in range(index.size):
        total += abs(np.float64(now[index[k]]) - np.float64(before[k]))
    return total


class Written(NamedTuple):
    """Entries written in a window: sorted distinct flat indices, and the value each held
    before its first write in the window."""

    index: np.ndarray
    before: np.ndarray


def _first_writes(
    index: np.ndarray, before: np.ndarray, more_index: np.ndarray, more_before: np.ndarray
) -> Written:
    """`Written` of `index`, `before` (a `Written`: sorted, distinct) followed by the pairs
    `more_index`, `more_before` in write order (negative indices: no write, skipped): for an
    entry written more than once, its earliest value before."""
    n = len(more_index)
    shift = max(n - 1, 1).bit_length()  # positions take the key's low `shift` bits
    # (index, position) as one int64 key, made and checked in one compiled pass; a plain sort
    # of the keys, then one compiled merge with the earlier writes
    keys, fits = _write_keys(more_index, shift, 1 << (62 - shift))
    if fits:
        keys.sort()
        return Written(*_merge_first(index, before, keys, shift, more_before))
    mine = more_index >= 0
    idx = np.concatenate([index, more_index[mine]])
    values = np.concatenate([before, more_before[mine]])
    order = np.argsort(idx, kind="stable")  # stable: the earliest write first in each run
    s = idx[order]
    first = _runs_start(s)
    return Written(s[first], values[order[first]])


@jit
def _write_keys(index: np.ndarray, shift: int, limit: int) -> tuple[np.ndarray, bool]:
    """The keys `index[k] << shift | k` of the nonnegative entries, in order; False (and no
    keys) if an index is at least `limit` (the key would overflow)."""
    keys = np.empty(index.size, dtype=np.int64)
    m = 0
    for k in range(index.size):
        i = index[k]
        if i >= 0:
            if i >= limit:
                return keys[:0], False
            keys[m] = (i << shift) | k
            m += 1
    return keys[:m], True


@jit
def _merge_first(index, before, keys, shift: int, more_before) -> tuple[np.ndarray, np.ndarray]:
    """Merge the sorted distinct `index` (values `before`) with the sorted keys `i << shift |
    position` (values `more_before[position]`): each distinct index once, with the value of its
    earliest write (`index`'s, then the lowest position's)."""
    out_index = np.empty(index.size + keys.size, dtype=np.int64)
    out_values = np.empty(index.size + keys.size, dtype=before.dtype)
    low = (1 << shift) - 1
    j = m = 0
    for k in range(keys.size):
        i = keys[k] >> shift
        if m and i == out_index[m - 1]:
            continue  # a later write of an entry already taken
        while j < index.size and index[j] <= i:
            out_index[m], out_values[m] = index[j], before[j]
            j += 1
            m += 1
        if m and i == out_index[m - 1]:
            continue  # written before: that value is the earliest
        out_index[m], out_values[m] = i, more_before[keys[k] & low]
        m += 1
    while j < index.size:
        out_index[m], out_values[m] = index[j], before[j]
        j += 1
        m += 1
    return out_index[:m], out_values[:m]


def _load_kernels(dtype: np.dtype) -> None:
    """Compile (or load from numba's cache) the log's readers' kernels for a table of `dtype`
    now, before the training loop's clock runs, not at its first logging point."""
    one, idx = np.zeros(1, dtype=dtype), np.zeros(1, dtype=np.int64)
    keys, _ = _write_keys(idx, 1, 1 << 61)
    _merge_first(idx, one, keys, 1, one)
    _merge_distinct(idx, idx, np.zeros(2, dtype=np.int64))
    _written_change(one, idx, one)
    _repacked(one, idx, one, idx)


class WriteLog:
    """The table entries the training ticks wrote since the last `drain`, with their values
    before.

    `slot()` is the pair of `[num_envs]` arrays the next tick writes into: the flat index of the
    entry each env writes (int64, -1: none) and that entry's value before the tick (the table's
    dtype). `drain()` returns the `Written` since the last drain. It holds 12-16 bytes per
    distinct entry written in a window (at most a few times the table, were every entry written
    between two logging points).
    """

    def __init__(self, num_envs: int, dtype: torch.dtype = torch.float32) -> None:
        self.num_envs = int(num_envs)
        np_dtype = numpy_dtype(dtype)
        self._index = np.empty(_CHUNK_TICKS * self.num_envs, dtype=np.int64)
        self._before = np.empty(_CHUNK_TICKS * self.num_envs, dtype=np_dtype)
        self._used = 0  # slots handed out of the current chunk
        self._empty = Written(np.empty(0, dtype=np.int64), np.empty(0, dtype=np_dtype))
        self._done = self._empty  # compacted
        _load_kernels(np_dtype)

    def slot(self) -> tuple[np.ndarray, np.ndarray]:
        B = self.num_envs
        if self._used == _CHUNK_TICKS:
            self._compact()
        a, b = self._used * B, (self._used + 1) * B
        self._used += 1
        return self._index[a:b], self._before[a:b]

    def _compact(self) -> None:
        if self._used:
            n = self._used * self.num_envs
            self._done = _first_writes(*self._done, self._index[:n], self._before[:n])
        self._used = 0

    def drain(self) -> Written:
        self._compact()
        out, self._done = self._done, self._empty
        return out


def drain(writes: WriteLog | None) -> Written | None:
    """`writes.drain()`; None without a log (its readers then compare the whole table)."""
    return None if writes is None else writes.drain()


class QChange:
    """`train/q_delta`: mean |Q_now - Q_before| over the table, Q_before = the table at the
    previous logging point (`measure` moves it on).

    Q_before is known one of two ways: only where the table was written since that point
    (`pending`, `pending_before`: the written entries and their values before their first
    write), fed by a `WriteLog` through `add`; or as a whole copy (`before`) when no log feeds it
    (`logged` False) or for the first window of a run resumed from a whole Q_before.
    """

    def __init__(
        self, values: torch.Tensor, before: torch.Tensor | None = None, *, logged: bool = True
    ) -> None:
        """`before`: Q_before as a whole table (None: the table now is Q_before)."""
        self.values = values  # the live [S, A] table
        # its memory as numpy, made once
        self._flat = values.reshape(-1).numpy()
        self.numel = values.numel()
        self.logged = logged
        if before is None and not logged:
            before = values
        self.before: torch.Tensor | None = None if before is None else before.clone()
        self._before_flat = None if self.before is None else self.before.reshape(-1).numpy()
        self._empty = Written(np.empty(0, dtype=np.int64), self._now()[:0].copy())
        self.pending, self.pending_before = self._empty
        if not logged:  # load its kernels now, not at the first logging point
            one = np.zeros(1, dtype=self._empty.before.dtype)
            _changed_sum(one, one.copy(), False)
            bits = one.view(_BITS[one.itemsize])
            _differing(bits, bits)

    def _now(self) -> np.ndarray:
        return self._flat

    def add(self, written: Written | None) -> None:
        """Entries written since the last call (None: no log; the next figure compares the
        whole table)."""
        if written is None:
            if self.before is None:
                raise ValueError("QChange fed by a write log was handed none")
            return
        if self.before is None:
            if len(self.pending):
                written = _first_writes(self.pending, self.pending_before, *written)
            self.pending, self.pending_before = written

    def measure(self) -> float:
        now = self._now()
        if self.before is not None:  # the whole table against its copy
            total = _changed_sum(now, self._before_flat, not self.logged)
            if self.logged:  # a log feeds the next window
                self.before = self._before_flat = None
        else:
            total = _written_change(now, self.pending, self.pending_before)
        self.pending, self.pending_before = self._empty
        return total / self.numel

    def state(self) -> dict:
        """For a checkpoint: Q_before as the entries where it may differ from the table (those
        whose bits differ, for a whole copy kept without a log: none at a checkpoint on a
        logging point, so no copy or scan of a second table in the checkpoint). The arrays are
        not written in place afterwards (a window's entries are replaced, not changed)."""
        if self.before is not None:
            bits = _BITS[self._flat.itemsize]
            index = _differing(self._flat.view(bits), self._before_flat.view(bits))
            before = torch.from_numpy(self._before_flat[index])
            return {"q_before_entries": {"index": torch.from_numpy(index), "values": before}}
        index, values = torch.from_numpy(self.pending), torch.from_numpy(self.pending_before)
        return {"q_before_entries": {"index": index, "values": values}}

    @classmethod
    def from_checkpoint(cls, values: torch.Tensor, ckpt: dict, *, logged: bool = True) -> QChange:
        """The Q-change of a resumed run (`values` already holds the checkpoint's table); a
        `ValueError` (or `KeyError`, `TypeError`) if its `q_before_entries` do not fit it."""
        entries = ckpt["q_before_entries"]
        idx = entries["index"].numpy().astype(np.int64)
        old = entries["values"].to(values.dtype).numpy()
        if idx.ndim != 1 or old.shape != idx.shape:
            raise ValueError("q_before_entries: index and values of different shapes")
        if len(idx) and not (
            np.all(idx[1:] > idx[:-1]) and 0 <= idx[0] and idx[-1] < values.numel()
        ):
            raise ValueError("q_before_entries: indices not sorted, distinct and in range")
        if not logged:  # a whole copy, with the entries' values
            before = values.clone()
            before.reshape(-1)[torch.from_numpy(idx)] = torch.from_numpy(old)
            return cls(values, before, logged=False)
        q = cls(values, logged=True)
        q.pending, q.pending_before = Written(idx, old.copy())
        return q


@jit
def _repacked(now: np.ndarray, nonzero: np.ndarray, kept: np.ndarray, pending: np.ndarray):
    """The nonzero entries of `now` (sorted flat indices, their values) from those of the last
    pack (`nonzero`, their values then `kept`) and the entries written since (`pending`; both
    sorted, distinct): one merge that reads only the written entries from the table (the others
    still hold their kept values); and whether the written entries are finite."""
    out_index = np.empty(nonzero.size + pending.size, dtype=np.int64)
    out_values = np.empty(nonzero.size + pending.size, dtype=now.dtype)
    i = j = m = 0
    finite = True
    while i < nonzero.size or j < pending.size:
        if j == pending.size or (i < nonzero.size and nonzero[i] < pending[j]):
            x, v = nonzero[i], kept[i]  # not written since: as it was, nonzero
            i += 1
        else:
            x = pending[j]
            i += i < nonzero.size and nonzero[i] == x
            j += 1
            v = now[x]
            finite = finite and np.isfinite(v)
            if v == 0:
                continue
        out_index[m], out_values[m] = x, v
        m += 1
    return out_index[:m], out_values[:m], finite


@jit
def _scanned(now: np.ndarray):
    """The nonzero entries of `now` (sorted flat indices, their values) and whether all are
    finite, in one pass."""
    out_index = np.empty(now.size, dtype=np.int64)
    out_values = np.empty(now.size, dtype=now.dtype)
    m = 0
    finite = True
    for i in range(now.size):
        v = now[i]
        finite = finite and np.isfinite(v)
        if v != 0:
            out_index[m], out_values[m] = i, v
            m += 1
    return out_index[:m], out_values[:m], finite


class PackedTable:
    """`pack_table` of the live table, refreshed from the entries written since the last
    `pack` (`add`), so a checkpoint does not scan the whole table."""

    def __init__(self, values: torch.Tensor, *, zero: bool) -> None:
        """`zero`: the table is all zero now (a fresh run); else the first `pack` scans it."""
        self.values = values
        self._flat = values.reshape(-1).numpy()  # (made once, as `QChange`'s)
        # sorted indices of the nonzero entries (and their values then) and the entries written
        # since the last pack (None: unknown)
        empty = np.empty(0, dtype=np.int64)
        self.nonzero: np.ndarray | None = empty if zero else None
        self._kept = self._flat[:0].copy()
        self.pending: np.ndarray | None = empty if zero else None
        # load the packs' kernels now, not at the first checkpoint
        one = self._flat[:1]
        _scanned(one)
        _repacked(one, empty, one[:0], empty)
        # the windows' written entries not yet merged into `pending`: merged at `pack`, or once
        # they hold `MERGE_MIN` entries and as many as `pending` (so each merge's pass over
        # `pending` is paid for by as many new entries, and what waits stays within twice the
        # table's written entries), in one sort
        self._windows: list[np.ndarray] = []
        self._held = 0

    MERGE_MIN = 1 << 16

    def add(self, written: Written | None) -> None:
        if self.nonzero is None or self.pending is None:
            return
        if written is None:  # unknown: the next pack scans the table
            self.pending, self._windows, self._held = None, [], 0
            return
        self._windows.append(written.index)
        self._held += len(written.index)
        if self._held >= max(self.MERGE_MIN, len(self.pending)):
            self._merge()

    def _merge(self) -> None:
        windows = self._windows
        if not windows:
            return
        if len(windows) == 1:
            index = windows[0]
        else:  # the windows' indices, sorted, each once
            index = np.concatenate(windows)
            index.sort()
            index = index[_runs_start(index)]
        self.pending = _union(self.pending, index)
        self._windows, self._held = [], 0

    def pack(self) -> tuple[torch.Tensor | dict, bool]:
        """The packed table and whether the entries written since the last pack are finite (all
        entries, the first time or after an overflow)."""
        now = self._flat
        self._merge()
        if self.nonzero is None or self.pending is None:
            index, values, finite = _scanned(now)
        else:  # only the written entries can have become zero or nonzero
            index, values, finite = _repacked(now, self.nonzero, self._kept, self.pending)
        self.nonzero, self._kept, self.pending = index, values, np.empty(0, dtype=np.int64)
        return _packed(self.values, now, index, values), finite


class TableWatch:
    """The two readers of a training loop's `WriteLog`: the Q-change curve (`q_delta`) and the
    checkpoint's packed table (`pack`); each call first hands them the entries written since."""

    def __init__(self, writes: WriteLog | None, q_change: QChange, packed: PackedTable) -> None:
        """`writes` None: no log, every call compares or scans the whole table."""
        self.writes, self.q_change, self.packed = writes, q_change, packed

    @classmethod
    def fresh(cls, writes: WriteLog | None, values: torch.Tensor) -> TableWatch:
        """For a run that starts from the all-zero table `values`."""
        q_change = QChange(values, logged=writes is not None)
        return cls(writes, q_change, PackedTable(values, zero=True))

    @classmethod
    def resumed(cls, writes: WriteLog | None, values: torch.Tensor, ckpt: dict) -> TableWatch:
        """For a run resumed from `ckpt` (`values` already holds its table); raises what
        `QChange.from_checkpoint` raises on damaged `q_before_entries`."""
        q_change = QChange.from_checkpoint(values, ckpt, logged=writes is not None)
        return cls(writes, q_change, PackedTable(values, zero=False))

    def _drain(self) -> None:
        written = drain(self.writes)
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

    def replaced(self) -> None:
        """The table was overwritten whole after training (the kept table put back,
        `learning/best_table.py`): the next pack scans it."""
        self._drain()
        self.packed.add(None)


__all__ = ["PackedTable", "QChange", "TableWatch", "WriteLog", "Written", "drain", "pack_table"]
