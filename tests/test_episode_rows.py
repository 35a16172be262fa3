"""`records/episode_rows.py` against csv.writer: the rows of `episodes.csv` made in compiled
code are byte for byte what csv.writer writes, across calls, hash-table growth and restarts."""

from __future__ import annotations

import csv
import io

import numpy as np
import pytest

from hybridq.records.episode_rows import EpisodeRows
from hybridq.world.outcomes import OUTCOME_NAMES


def csv_rows(first: int, returns, steps, outcomes) -> bytes:
    out = io.StringIO(newline="")
    writer = csv.writer(out)
    for i, r, s, o in zip(
        range(first, first + len(returns)), returns, steps, outcomes, strict=True
    ):
        writer.writerow([i, f"{float(r):.6g}", int(s), OUTCOME_NAMES[o]])
    return out.getvalue().encode()


@pytest.mark.parametrize("max_texts", [3, 1 << 16])
def test_rows_match_csv_writer_over_many_calls(max_texts):
    """Thousands of distinct triples (the table grows several times; with `max_texts` 3 it also
    starts again), repeats, float32 returns, -0.0, inf and NaN, and indices across digit
    boundaries up to 19 digits."""
    rng = np.random.default_rng(0)
    rows = EpisodeRows(max_texts)
    specials = np.array([0.0, -0.0, np.inf, -np.inf, np.nan, 1e-30, -123456.5, 1e16])
    firsts = [0, 1, 8, 95, 999, 10**6 - 3, 10**12 - 2, 9 * 10**18 - 5]
    for call in range(40):
        n = int(rng.integers(0, 300))
        returns = rng.normal(0, 50, n).astype(np.float32).astype(np.float64)
        if call % 3 == 0:  # few distinct triples, as a static map's runs
            returns = rng.choice(returns[:4] if n >= 4 else specials, n)
        pick = rng.random(n) < 0.1
        returns[pick] = rng.choice(specials, int(pick.sum()))
        steps = rng.integers(0, 2000 if call % 2 else 5, n)
        outcomes = rng.integers(0, len(OUTCOME_NAMES), n)
        first = firsts[call % len(firsts)] + call
        got = rows.rows(first, returns, steps, outcomes)
        assert got == csv_rows(first, returns, steps, outcomes), call


def test_rows_take_lists_and_refuse_bad_input():
    rows = EpisodeRows()
    assert rows.rows(7, [1.5, -0.0], [3, 4], [0, 2]) == csv_rows(7, [1.5, -0.0], [3, 4], [0, 2])
    assert rows.rows(0, [], [], []) == b""
    with pytest.raises(ValueError, match="outcome outside"):
        rows.rows(0, [1.0], [1], [len(OUTCOME_NAMES)])
    with pytest.raises(ValueError, match="negative"):
        rows.rows(0, [1.0], [-1], [0])
    with pytest.raises(ValueError, match="2 returns, 1 steps"):
        rows.rows(0, [1.0, 2.0], [1], [0, 0])
    # a refused call leaves nothing behind: the same triples come out right afterwards
    assert rows.rows(9, [1.5, 2.5], [3, 1], [0, 1]) == csv_rows(9, [1.5, 2.5], [3, 1], [0, 1])
    with pytest.raises(ValueError, match="outcome outside"):
        rows.rows(0, [4.5, 5.5], [2, 2], [1, len(OUTCOME_NAMES)])
    assert rows.rows(3, [4.5], [2], [1]) == csv_rows(3, [4.5], [2], [1])
    with pytest.raises(ValueError, match="negative"):
        rows.rows(0, [6.5, 7.0], [2, -1], [0, 0])
    assert rows.rows(5, [6.5], [2], [0]) == csv_rows(5, [6.5], [2], [0])
