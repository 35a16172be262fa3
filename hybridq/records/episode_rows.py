"""The rows of `episodes.csv`, made in compiled code: the bytes `csv.writer` writes for
`(index, f"{return:.6g}", steps, outcome name)`.

Kept because it pays on long runs: `csv.writer` cost a 300k-episode generated run ~15 % of its
training time (docs/performance.md). A batch repeats few returns, so each return's text is
formatted once in Python (`%.6g`) and kept; a hash table over the returns' bits finds it again,
and a second kernel writes each row's index, return text, steps and outcome name into one byte
buffer.
"""

from __future__ import annotations

import contextlib
from itertools import accumulate

import numpy as np

from hybridq.world import kernels
from hybridq.world.kernels import jit, jit_inline
from hybridq.world.outcomes import OUTCOME_NAMES

_EMPTY = -1
_INDEX_DIGITS = 20  # digits of the largest int64
_ROW_BYTES = 2 * _INDEX_DIGITS + 5  # a row but its return text and outcome name: 3 commas, CRLF


@jit
def _find_texts(key_return, text_of_slot, return_bits, steps, outcomes, max_outcome, ids, new_rows):
    """The text id of each row's return (by its bits) in the open-addressing table
    (`text_of_slot` -1: empty); a return not in it gets the next id (`new_rows[0]` holds the
    first free one) and its row goes to `new_rows[1:]`. Returns how many are new, or -1
    (nothing inserted) for a negative steps or an outcome outside 0..`max_outcome`. The table
    has room for all of them (the caller's check)."""
    for i in range(return_bits.size):
        if steps[i] < 0 or outcomes[i] < 0 or outcomes[i] > max_outcome:
            return -1
    mask = np.uint64(key_return.size - 1)
    next_id = new_rows[0]
    new = 0
    for i in range(return_bits.size):
        a = return_bits[i]
        h = a * np.uint64(0x9E3779B97F4A7C15)
        j = (h ^ (h >> np.uint64(29))) & mask
        while True:
            found = text_of_slot[j]
            if found == _EMPTY:
                key_return[j] = a
                text_of_slot[j] = ids[i] = next_id + new
                new += 1
                new_rows[new] = i
                break
            if key_return[j] == a:
                ids[i] = found
                break
            j = (j + np.uint64(1)) & mask
    return new


@jit_inline
def _put_digits(v, out, p):
    """The decimal digits of `v` >= 0 at `out[p:]`; returns the position after them."""
    digits = 1
    t = v // 10
    while t > 0:
        digits += 1
        t //= 10
    q = p + digits
    while True:
        q -= 1
        out[q] = 48 + v % 10
        v //= 10
        if q == p:
            break
    return p + digits


@jit_inline
def _put_text(texts, start, k, out, p):
    for c in range(start[k], start[k + 1]):
        out[p] = texts[c]
        p += 1
    return p


@jit
def _write_rows(first_index, ids, steps, outcomes, texts, text_start, names, name_start, out):
    """Row i: `first_index + i`, return text `ids[i]`, `steps[i]`, outcome name `outcomes[i]`,
    comma-separated, CRLF-ended; returns the bytes written."""
    p = 0
    for i in range(ids.size):
        p = _put_digits(first_index + i, out, p)
        out[p] = 44  # ,
        p = _put_text(texts, text_start, ids[i], out, p + 1)
        out[p] = 44
        p = _put_digits(steps[i], out, p + 1)
        out[p] = 44
        p = _put_text(names, name_start, outcomes[i], out, p + 1)
        out[p] = 13  # \r
        out[p + 1] = 10  # \n
        p += 2
    return p


def _wrapping() -> contextlib.AbstractContextManager:
    """Where numba is missing the hash runs on numpy's uint64 scalars, which warn as they
    wrap around (as intended); compiled, it wraps silently."""
    if kernels.numba is None:
        return np.errstate(over="ignore")
    return contextlib.nullcontext()


class EpisodeRows:
    """Makes `episodes.csv` rows (bytes) from arrays of returns, steps and outcomes; keeps up
    to `max_texts` returns' texts between calls (then starts again)."""

    def __init__(self, max_texts: int = 1 << 16) -> None:
        self.max_texts = max_texts
        self._ids = np.empty(256, dtype=np.int64)  # per row of a call; grown as needed
        self._new_rows = np.empty(257, dtype=np.int64)
        self._out = np.empty(1 << 14, dtype=np.uint8)
        names = [name.encode() for name in OUTCOME_NAMES]
        self._names = np.frombuffer(b"".join(names), dtype=np.uint8)
        self._name_start = np.cumsum([0] + [len(n) for n in names], dtype=np.int64)
        self._longest_name = max(len(n) for n in names)
        self._clear(1 << 12)  # slots: room for 2048 texts before it grows

    def _clear(self, slots: int) -> None:
        self._new_table(slots)
        self._texts = np.empty(slots * 8, dtype=np.uint8)
        self._text_start = np.zeros(slots // 2 + 1, dtype=np.int64)  # k: [start[k], start[k+1])
        self._count = 0
        self._longest = 0

    def _new_table(self, slots: int) -> None:
        self._key_return = np.zeros(slots, dtype=np.uint64)
        self._text_of_slot = np.full(slots, _EMPTY, dtype=np.int64)

    def _make_room(self, rows: int) -> None:
        """Start again past `max_texts`; grow the table to keep it at most half full, and the
        per-row buffers to `rows`."""
        if rows > len(self._ids):
            self._ids = np.empty(rows, dtype=np.int64)
            self._new_rows = np.empty(rows + 1, dtype=np.int64)
        if self._count > self.max_texts:
            self._clear(len(self._key_return))
        slots = len(self._key_return)
        if 2 * (self._count + rows) <= slots:
            return
        while 2 * (self._count + rows) > slots:
            slots *= 2
        kept = self._text_of_slot != _EMPTY  # the returns kept, inserted again in id order
        key_return = self._key_return[kept][np.argsort(self._text_of_slot[kept])]
        self._new_table(slots)
        zeros = np.zeros(len(key_return), dtype=np.int64)
        new_rows = np.zeros(len(key_return) + 1, dtype=np.int64)
        with _wrapping():
            _find_texts(
                self._key_return, self._text_of_slot, key_return, zeros, zeros, 0,
                np.empty(len(key_return), np.int64), new_rows,
            )  # fmt: skip

    def _add_texts(self, texts: list[bytes]) -> None:
        """Append new texts (ids `_count`, `_count + 1`, ...); plain Python where numpy's
        small calls cost more than they do."""
        joined = b"".join(texts)
        count = self._count + len(texts)
        start = int(self._text_start[self._count])
        end = start + len(joined)
        if end > len(self._texts):
            grown = np.empty(max(2 * len(self._texts), end), dtype=np.uint8)
            grown[:start] = self._texts[:start]
            self._texts = grown
        self._texts[start:end] = np.frombuffer(joined, dtype=np.uint8)
        if count + 1 > len(self._text_start):
            grown = np.zeros(max(2 * len(self._text_start), count + 1), dtype=np.int64)
            grown[: self._count + 1] = self._text_start[: self._count + 1]
            self._text_start = grown
        lengths = [len(t) for t in texts]
        self._text_start[self._count + 1 : count + 1] = list(accumulate(lengths, initial=start))[1:]
        self._count = count
        self._longest = max(self._longest, *lengths)

    def rows(self, first_index: int, returns, steps, outcomes) -> bytes:
        """The rows of episodes `first_index, first_index + 1, ...`: what csv.writer writes for
        `[index, f"{return:.6g}", steps, OUTCOME_NAMES[outcome]]` each."""
        returns = np.ascontiguousarray(returns, dtype=np.float64)
        steps = np.ascontiguousarray(steps, dtype=np.int64)
        outcomes = np.ascontiguousarray(outcomes, dtype=np.int64)
        n = len(returns)
        if not len(steps) == len(outcomes) == n:
            raise ValueError(f"{n} returns, {len(steps)} steps, {len(outcomes)} outcomes")
        if not n:
            return b""
        if first_index < 0:
            raise ValueError(f"negative episode index {first_index}")
        self._make_room(n)
        ids, new_rows = self._ids[:n], self._new_rows
        new_rows[0] = self._count
        max_outcome = len(OUTCOME_NAMES) - 1
        with _wrapping():
            new = _find_texts(
                self._key_return, self._text_of_slot, returns.view(np.uint64), steps, outcomes,
                max_outcome, ids, new_rows,
            )  # fmt: skip
        if new < 0:
            raise ValueError(f"negative steps or an outcome outside 0..{max_outcome}")
        if new:
            self._add_texts([b"%.6g" % r for r in returns[new_rows[1 : new + 1]].tolist()])
        size = n * (_ROW_BYTES + self._longest + self._longest_name)
        if size > len(self._out):
            self._out = np.empty(2 * size, dtype=np.uint8)
        size = _write_rows(
            first_index, ids, steps, outcomes, self._texts, self._text_start, self._names,
            self._name_start, self._out,
        )  # fmt: skip
        return self._out[:size].tobytes()


def load_kernels() -> None:
    """Compile (or load from numba's cache) the kernels now, not in the training loop."""
    EpisodeRows().rows(0, np.zeros(1), np.zeros(1, np.int64), np.zeros(1, np.int64))


__all__ = ["EpisodeRows", "load_kernels"]
