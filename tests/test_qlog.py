"""The written-entries log (`hybridq.learning.qlog`): the Q-change and the packed checkpoint table
it gives must be the ones a scan of the whole table gives.

- `QChange.measure` over the written entries equals the whole-table figure bit for bit (the
  log unknown: `pending` None), and the float64 mean |Q_now - Q_before| to rounding;
- `PackedTable.pack` equals `pack_table` of the whole table (sparse and dense), and its finite check
  sees a non-finite value written since the last pack;
- `WriteLog` returns the distinct written indices (-1 dropped) with each entry's value before its
  first write, across chunk compactions;
- a checkpoint's `q_before_entries` restores the Q-change state exactly.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from hybridq.learning.qlog import PackedTable, QChange, WriteLog, _first_writes, pack_table


def _write_ticks(rng, values: torch.Tensor, log: WriteLog, ticks: int, zero_some: bool = False):
    """Random ticks' writes as the training ticks log them; returns {index: value before its
    first write} (a reference kept here, independent of the log)."""
    flat = values.reshape(-1).numpy()
    first: dict[int, float] = {}
    for _ in range(ticks):
        index, before = log.slot()
        idx = rng.integers(0, flat.size, log.num_envs)
        idx[rng.random(log.num_envs) < 0.3] = -1  # envs that did not learn
        index[:] = idx
        before[:] = flat[np.maximum(idx, 0)]  # all envs read the table before the tick's update
        for i in idx[idx >= 0]:
            first.setdefault(int(i), float(flat[i]))
        for i in idx[idx >= 0]:
            # some writes put back the old value or write a zero: they must not count
            r = rng.random()
            if zero_some and r < 0.1:
                flat[i] = 0.0
            elif r > 0.2:
                flat[i] = np.float32(rng.normal())
    return first


def _same_pack(a, b) -> bool:
    if isinstance(a, torch.Tensor) or isinstance(b, torch.Tensor):
        return isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor) and torch.equal(a, b)
    return (
        a["shape"] == b["shape"]
        and torch.equal(a["index"], b["index"])
        and torch.equal(a["values"], b["values"])
    )


def test_write_log_gives_first_writes_across_compactions() -> None:
    rng = np.random.default_rng(0)
    values = torch.from_numpy(rng.normal(size=(500, 4)).astype(np.float32))
    log = WriteLog(16)
    want = _write_ticks(rng, values, log, 150)  # > 64 ticks: compacted twice
    got = log.drain()
    assert got.index.tolist() == sorted(want)
    assert got.before.tolist() == [want[i] for i in sorted(want)]
    assert len(log.drain().index) == 0  # drained


@pytest.mark.parametrize("n", [1, 2, 3, 4, 5, 255, 256, 257, 4096])
@pytest.mark.parametrize("top", [10, 1 << 40, 1 << 61])  # 1 << 61: keys too big, the argsort
def test_first_writes_keep_each_entry_earliest_value(n: int, top: int) -> None:
    rng = np.random.default_rng(n)
    done_index = np.unique(rng.integers(0, top, max(n // 3, 1)))
    done_before = rng.normal(size=len(done_index)).astype(np.float32)
    index = rng.integers(0, top, n)
    index[: n // 2] = rng.choice(done_index, n // 2)  # entries written before and again
    before = rng.normal(size=n).astype(np.float32)
    want: dict[int, float] = {}
    for i, b in zip([*done_index, *index], [*done_before, *before], strict=True):
        want.setdefault(int(i), float(b))
    got = _first_writes(done_index, done_before, index, before)
    assert got.index.tolist() == sorted(want)
    assert got.before.tolist() == [want[i] for i in sorted(want)]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_q_change_over_written_entries_equals_the_whole_table(seed: int) -> None:
    rng = np.random.default_rng(seed)
    values = torch.from_numpy(rng.normal(size=(300, 5)).astype(np.float32))
    tracked, full = QChange(values), QChange(values, logged=False)
    log = WriteLog(32)
    for window in range(4):
        before = values.clone()
        _write_ticks(rng, values, log, 20 + 30 * window)
        tracked.add(log.drain())
        full.add(None)  # no log: compares the whole table with its copy
        a, b = tracked.measure(), full.measure()
        assert a == b  # bit for bit
        want = (values.double() - before.double()).abs().mean().item()
        assert a == pytest.approx(want, rel=1e-12, abs=0)
        assert torch.equal(full.before, values)  # the copy moved on
    assert tracked.measure() == 0.0  # nothing written since


def test_whole_copy_is_checkpointed_as_the_entries_whose_bits_differ() -> None:
    """Without a log, Q_before is a whole copy; a checkpoint keeps only the entries whose bits
    differ from the table (none right after a logging point), and a run resumed from them has
    the same copy bit for bit (-0.0 against 0.0 and NaN included) and the same next figure."""
    rng = np.random.default_rng(5)
    values = torch.from_numpy(rng.normal(size=(300, 4)).astype(np.float32))
    q = QChange(values, logged=False)
    values[:10] = 0.0
    q.add(None)
    q.measure()
    values[0, 0], values[1, 1] = -0.0, float("nan")  # -0.0 == 0.0: not copied back
    q.add(None)
    q.measure()
    state = q.state()
    assert state["q_before_entries"]["index"].tolist() == [0]  # -0.0 vs 0.0 (NaN: copied)
    values[50:60] += 1.0  # a checkpoint between logging points
    state = q.state()
    assert state["q_before_entries"]["index"].tolist() == [0, *range(200, 240)]
    resumed = QChange.from_checkpoint(values, state, logged=False)
    assert torch.equal(resumed.before.view(torch.int32), q.before.view(torch.int32))
    values[100:110] -= 2.0
    q.add(None)
    resumed.add(None)
    a, b = q.measure(), resumed.measure()
    assert math.isnan(a) and math.isnan(b)  # (the NaN entry counts in both)


def test_q_change_restores_from_checkpoint_state() -> None:
    rng = np.random.default_rng(3)
    values = torch.zeros(200, 5)
    q = QChange(values)
    log = WriteLog(8)
    _write_ticks(rng, values, log, 10)
    q.add(log.drain())
    q.measure()
    _write_ticks(rng, values, log, 10)  # a checkpoint between logging points...
    q.add(log.drain())
    state = q.state()
    assert set(state) == {"q_before_entries"}
    resumed = QChange.from_checkpoint(values, state)
    unlogged = QChange.from_checkpoint(values, state, logged=False)  # ... read without a log
    _write_ticks(rng, values, log, 10)
    written = log.drain()
    q.add(written)
    resumed.add(written)
    unlogged.add(None)
    figure = q.measure()
    assert figure > 0 and resumed.measure() == figure and unlogged.measure() == figure
    # entries outside the table (a negative index too), unsorted or of mismatched length
    for index, old in (([-1], [0.5]), ([1000], [0.5]), ([3, 2], [0.5, 0.5]), ([1, 2], [0.5])):
        bad = {"q_before_entries": {"index": torch.tensor(index), "values": torch.tensor(old)}}
        for logged in (True, False):
            with pytest.raises(ValueError, match="q_before_entries"):
                QChange.from_checkpoint(values, bad, logged=logged)


def test_packed_table_equals_a_full_pack() -> None:
    rng = np.random.default_rng(4)
    values = torch.zeros(2000, 5)
    packed = PackedTable(values, zero=True)
    packed.MERGE_MIN = 40  # windows merged into `pending` between packs too
    log = WriteLog(16)
    # (ticks, logging windows) between packs: sparse, sparse, unchanged, more windows than
    # one merge holds, then dense
    merges = 0
    for ticks, windows in ((5, 1), (40, 3), (0, 1), (3, 20), (700, 2)):
        for _ in range(windows):
            _write_ticks(rng, values, log, ticks, zero_some=True)
            held = len(packed._windows)
            packed.add(log.drain())
            merges += len(packed._windows) <= held
        got, finite = packed.pack()
        assert finite and _same_pack(got, pack_table(values))
    assert isinstance(got, torch.Tensor)  # the last one: more than a third nonzero, dense
    assert merges >= 3
    rescanned = PackedTable(values, zero=False)  # a resumed run: the first pack scans
    assert _same_pack(rescanned.pack()[0], pack_table(values))
    index, before = log.slot()
    index[:] = -1
    index[3] = 17
    before[3] = values.reshape(-1)[17]
    values.reshape(-1)[17] = float("inf")
    packed.add(log.drain())
    assert packed.pack()[1] is False
    assert PackedTable(values, zero=False).pack()[1] is False  # a whole scan sees it too


def test_union_of_sorted_distinct_indices_is_numpys() -> None:
    """`_union` (a linear merge) against `np.union1d`: overlaps, one side empty, equal sides."""
    from hybridq.learning.qlog import _union

    rng = np.random.default_rng(5)
    for size_a, size_b, high in [(0, 7, 10), (7, 0, 10), (50, 50, 60), (300, 20, 10**9), (5, 5, 5)]:
        a = np.unique(rng.integers(0, high, size_a))
        b = np.unique(rng.integers(0, high, size_b))
        got = _union(a, b)
        assert got.dtype == np.int64 and got.tolist() == np.union1d(a, b).tolist()
    assert _union(None, b) is None and _union(a, None) is None
