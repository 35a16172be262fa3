"""`world/draws.py`: `MTState` draws torch's numbers (the floats and ints `torch.rand` and
`torch.randint` gave from a generator of the same seed) and stands where numpy's `MT19937`
stands, across MT19937's twists; its checkpoint state; the counter draws against their
plain-Python twin (`maps/counter_draws.py`), exact to the bit."""

from __future__ import annotations

import numba
import numpy as np
import pytest
import torch

from hybridq.maps import counter_draws as twin
from hybridq.world.draws import (
    MAX_RANGE,
    MT_N,
    SEED_RANGE,
    MTState,
    below_threshold,
    episode_keys,
    next_key,
    remainder,
    tick_draw,
    uniform_index,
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


# -- counter draws ----------------------------------------------------------------------------

EDGE_KEYS = [0, 1, 2**63 - 1, 2**63, 2**64 - 1]
EDGE_FIELDS = [0, 1, 2**31, 2**32 - 1, 2**32, 2**63 - 1]
# tick_draw(0, 0, 0), next_key(0), env_key(0, 0), env_key(-1, 3)
PINNED = (0xA706DD2F4D197E6F, 0xB75A82B08AC83885, 0x1282C5CD2DEBCEE8, 0x1FB6528202A9C787)


@numba.njit
def _draws_in_a_kernel(keys, fields, ks, thresholds):
    """`tick_draw`, `next_key` and the helpers inlined in a caller, on typed arrays (the way
    the movers' kernels call them)."""
    n = fields.shape[0]
    z, index, hit = np.empty(n, np.uint64), np.empty(n, np.int64), np.empty(n, np.bool_)
    nxt = np.empty(n, np.int64)
    for i in range(n):
        f = fields[i]
        z[i] = tick_draw(keys[i], f[0], f[1])
        index[i] = uniform_index(z[i], ks[i])
        hit[i] = below_threshold(z[i], thresholds[i])
        nxt[i] = next_key(keys[i])
    return z, index, hit, nxt


def _cases():
    rng = np.random.default_rng(0)
    keys = [*EDGE_KEYS, *(int(k) for k in rng.integers(0, 2**64, 200, dtype=np.uint64))]
    cases = []
    for i, key in enumerate(keys):
        if i < len(EDGE_KEYS):
            fields = [[EDGE_FIELDS[(i + j) % len(EDGE_FIELDS)] for j in range(2)]]
            fields += [[f] * 2 for f in EDGE_FIELDS]
        else:
            fields = [[int(v) for v in rng.integers(0, 2**63, 2, dtype=np.int64)]]
            fields.append([int(v) for v in rng.integers(0, 1000, 2)])
        cases += [(key, f) for f in fields]
    return cases


def test_counter_draws_compiled_equal_the_plain_python_twin_bit_for_bit():
    cases = _cases()
    ks = [1, 2, 5, 7, 2**31, 2**32 - 1]
    k_of = [ks[i % len(ks)] for i in range(len(cases))]
    thresholds = [0, 1, 2**23, 2**24 - 1, 2**24]
    t_of = [thresholds[i % len(thresholds)] for i in range(len(cases))]
    keys = np.array([k for k, _ in cases], dtype=np.uint64)
    fields = np.array([f for _, f in cases], dtype=np.int64)
    z, index, hit, nxt = _draws_in_a_kernel(keys, fields, np.array(k_of), np.array(t_of))
    assert z.dtype == np.uint64
    for i, (key, f) in enumerate(cases):
        want = twin.tick_draw(key, *f)
        assert int(z[i]) == want, (key, f)  # exact ints: no float on the way
        assert int(index[i]) == twin.uniform_index(want, k_of[i]) < k_of[i]
        assert bool(hit[i]) == twin.below_threshold(want, t_of[i])
        assert int(nxt[i]) == twin.as_signed(twin.next_key(key))
        assert int(tick_draw(np.uint64(key), *f)) == want  # called from Python too
    # distinct fields, distinct draws (a key enters as key ^ step: random keys never meet so)
    distinct = {((k % 2**64) ^ f[0], f[1]) for k, f in cases}
    assert len({int(v) for v in z}) == len(distinct)
    # an int64 key (the state tensor's) is taken mod 2**64: -1 draws as 2**64 - 1
    rest = (fields[:2], np.array([5, 5]), np.array([0, 0]))
    signed = _draws_in_a_kernel(np.array([-1, 5], dtype=np.int64), *rest)[0]
    assert np.array_equal(signed, _draws_in_a_kernel(np.array([2**64 - 1, 5], np.uint64), *rest)[0])


def test_counter_draw_known_values_and_field_order():
    """splitmix64's published first output (seed 0), pinned draws (the hash is part of a run's
    numbers: the walkers' trajectories), and each field counts on its own."""
    assert twin.mix(twin.GOLDEN) == 0xE220A8397B1DCDAF
    pinned = (twin.tick_draw(0, 0, 0), twin.next_key(0), twin.env_key(0, 0), twin.env_key(-1, 3))
    assert pinned == PINNED, [hex(v) for v in pinned]
    assert twin.env_key(-1, 3) == twin.env_key(2**64 - 1, 3)  # a seed mod 2**64
    assert len({twin.tick_draw(0, 1, 0), twin.tick_draw(0, 0, 1), twin.tick_draw(2**40, 0, 0)}) == 3
    keys = episode_keys(5, 4)
    assert keys.dtype == torch.int64
    assert keys.tolist() == [twin.as_signed(twin.env_key(5, b)) for b in range(4)]


def test_counter_draw_twin_refuses_negative_and_oversized_fields():
    for bad in (-1, 2**63):
        with pytest.raises(ValueError, match="step"):
            twin.tick_draw(0, bad, 0)
        with pytest.raises(ValueError, match="env"):
            twin.env_key(0, bad)
    with pytest.raises(ValueError, match="k"):
        twin.uniform_index(5, 0)
    with pytest.raises(ValueError, match="probability"):
        twin.threshold_of(1.5)


def test_helpers_cover_their_ranges():
    top = 2**64 - 1
    assert twin.uniform_index(0, 7) == 0 and twin.uniform_index(top, 7) == 6
    assert int(uniform_index(top, 2**32 - 1)) == 2**32 - 2
    assert not twin.below_threshold(0, twin.threshold_of(0.0))  # p 0: never
    assert twin.below_threshold(top, twin.threshold_of(1.0))  # p 1: always
    assert twin.threshold_of(0.25) == 2**22
    assert below_threshold(top, 2**24) and not below_threshold(0, 0)
    # uniform over a large sample: each of 5 choices near a fifth, pause 0.25 near a quarter,
    # and a pause (low bits) independent of the choice (top bits)
    z = [twin.tick_draw(9, t, 0) for t in range(20000)]
    counts = np.bincount([twin.uniform_index(v, 5) for v in z], minlength=5)
    assert counts.min() > 3700 and counts.max() < 4300
    paused = [twin.below_threshold(v, 2**22) for v in z]
    assert 4700 < sum(paused) < 5300
    moved = np.bincount(
        [twin.uniform_index(v, 5) for v, p in zip(z, paused, strict=True) if not p], minlength=5
    )
    assert moved.min() > 2700 and moved.max() < 3300
