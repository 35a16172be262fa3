"""`world/draws.py`: `MTState` draws torch's numbers (the floats and ints `torch.rand` and
`torch.randint` gave from a generator of the same seed) and stands where numpy's `MT19937`
stands, across MT19937's twists; its checkpoint state."""

from __future__ import annotations

import numba
import numpy as np
import pytest
import torch

from hybridq.world.draws import (
    MAX_RANGE,
    MT_N,
    SEED_RANGE,
    MTState,
    remainder,
)

# sizes across the 624-word blocks (twists mid-call, at a call's end, right after one)
SIZES = [(1, 5), (7, 3), (616, 6), (1, 7), (1024, 5), (623, 3), (625, 2), (5000, 3)]


@pytest.mark.parametrize("seed", [0, 7, 2**40 + 3, -1, -12345, 2**64 - 1])
def test_draws_equal_torch_rand_and_randint(seed):
    """The one comparison with torch (its public draws): the numbers every run drew before
    hybridq owned its state, for the same seed."""
    ours, theirs = MTState(seed), torch.Generator().manual_seed(seed)
    for n, k in SIZES:
        assert torch.equal(ours.uniform(n), torch.rand(n, generator=theirs)), (n, k)
        assert torch.equal(ours.below(k, n), torch.randint(0, k, (n,), generator=theirs)), (n, k)


def test_a_seeds_high_32_bits_change_nothing_as_in_torch():
    a, b = MTState(7), MTState(5 << 32 | 7)
    assert torch.equal(a.uniform(700), b.uniform(700))
    assert not torch.equal(MTState(8).uniform(5), MTState(7).uniform(5))


def test_state_stands_where_numpys_mt19937_stands():
    """Key and position after each call are numpy's `MT19937` state after as many words: the
    twists and the position's convention are numpy's (an independent implementation)."""
    ours = MTState(12345)
    bits = np.random.MT19937()
    bits.state = {"bit_generator": "MT19937", "state": {"key": ours.key.copy(), "pos": MT_N}}
    assert int(ours.pos[0]) == MT_N  # seeded: twist before the first word
    for n, k in SIZES:
        words = bits.random_raw(2 * n)
        u, r = ours.uniform(n), ours.below(k, n)
        assert np.array_equal(u.numpy(), ((words[:n] & 0xFFFFFF) * 2.0**-24).astype(np.float32))
        assert np.array_equal(r.numpy(), (words[n:] % k).astype(np.int64))
        state = bits.state["state"]
        assert np.array_equal(ours.key, state["key"]) and int(ours.pos[0]) == state["pos"]


def test_remainder_is_exact_next_to_the_multiples():
    """The float quotient's corrections, on the words where it is off: next to multiples of
    large k, and at the top of the 32-bit range."""

    @numba.njit
    def remainders(ws, k):
        out = np.empty_like(ws)
        for i in range(ws.shape[0]):
            out[i] = remainder(ws[i], k, 1.0 / k)
        return out

    for k in (3, 7, 2**21 + 1, 2**27 - 1, MAX_RANGE):
        m = np.arange(1, (2**32 - 1) // k + 1, max(1, (2**32 // k) // 2000), dtype=np.int64)
        ws = np.concatenate([m * k - 1, m * k, m * k + 1, [2**32 - 1, 2**32 - 2, 0]])
        ws = ws[(ws >= 0) & (ws < 2**32)]
        assert np.array_equal(remainders(ws, k), ws % k), k


def test_below_is_word_mod_k_up_to_the_largest_range():
    ours = MTState(5)
    bits = np.random.MT19937()
    bits.state = {"bit_generator": "MT19937", "state": {"key": ours.key.copy(), "pos": MT_N}}
    for k in (1, 2, 3, 9, 1000, 2**20 + 7, 2**27 + 1, MAX_RANGE):
        assert np.array_equal(ours.below(k, 4000).numpy(), bits.random_raw(4000) % k), k
    for k in (0, MAX_RANGE + 1):
        with pytest.raises(ValueError, match="k must be in"):
            ours.below(k, 1)


def test_seeds_outside_the_range_are_refused():
    MTState(SEED_RANGE[0]), MTState(SEED_RANGE[1])
    for seed in (SEED_RANGE[0] - 1, SEED_RANGE[1] + 1):
        with pytest.raises(ValueError, match="outside"):
            MTState(seed)


def test_state_dict_continues_the_stream_and_bad_states_are_refused():
    a = MTState(3)
    a.uniform(1000)
    saved = a.state_dict()
    assert saved["mt_key"].dtype == torch.int64 and isinstance(saved["mt_pos"], int)
    b = MTState(99)
    b.load_state_dict(saved)
    assert torch.equal(a.uniform(900), b.uniform(900))
    c = a.copy()
    assert torch.equal(a.below(5, 10), c.below(5, 10))
    good = b.state_dict()
    bad = [
        {"mt_key": good["mt_key"]},
        {**good, "mt_key": good["mt_key"].double()},
        {**good, "mt_key": good["mt_key"][:-1]},
        {**good, "mt_key": torch.zeros(MT_N, dtype=torch.int64)},
        {**good, "mt_key": good["mt_key"] - 2**32},
        {**good, "mt_pos": MT_N + 1},
        {**good, "mt_pos": -1},
        torch.zeros(3),
    ]
    for state in bad:
        before = b.state_dict()
        with pytest.raises(ValueError):
            b.load_state_dict(state)
        after = b.state_dict()  # nothing half-set
        assert torch.equal(before["mt_key"], after["mt_key"])
        assert before["mt_pos"] == after["mt_pos"]
