"""Tests for hybridq.learning.qtable: the batched update, epsilon-greedy, schedule, size checks."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from hybridq.learning.qtable import (
    GIB,
    QTable,
    TableTooLarge,
    check_table_fits,
    epsilon_at,
    footprint_bytes,
    lazy_zeros,
    table_bytes,
)
from hybridq.world.draws import MTState

T, F = True, False


def _tensors(rows):
    """Columns (s, a, r, s', terminated, learn) of a list of per-env rows."""
    s, a, r, s2, term, learn = zip(*rows, strict=True)
    return (
        torch.tensor(s),
        torch.tensor(a),
        torch.tensor(r, dtype=torch.float32),
        torch.tensor(s2),
        torch.tensor(term),
        torch.tensor(learn),
    )


def _scratch_is_clean(q: QTable) -> bool:
    return not q.scratch().any()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_update_hand_computed_two_state_example(dtype):
    # alpha 0.5, gamma 0.9; Q[0] = [1, 2], Q[1] = [4, 3].
    q = QTable(2, 2, dtype=dtype)
    q.values.copy_(torch.tensor([[1.0, 2.0], [4.0, 3.0]]))
    rows = [
        # s  a    r    s'  term learn
        (0, 0, 1.0, 1, F, T),  # target 1 + 0.9*max(4, 3) = 4.6
        (0, 0, -1.0, 1, F, T),  # target -1 + 3.6 = 2.6; same (s, a): mean 3.6, applied once
        (1, 0, -2.0, 0, T, T),  # terminated: target -2 (no bootstrap) -> Q[1,0] = 4 + .5*(-6) = 1
        (1, 1, 0.0, 0, F, T),  # target 0 + 0.9*max(Q_pre[0]) = 0.9*2 = 1.8
        (0, 1, 100.0, 1, F, F),  # masked: changes nothing
    ]
    q.update(*_tensors(rows), alpha=0.5, gamma=0.9)
    # Q[0,0] = 1 + 0.5*(3.6 - 1) = 2.3 (with sequential or post-update reads of Q[1] it would use
    # max(1, 3) = 3 instead of 4); Q[1,1] = 3 + 0.5*(1.8 - 3) = 2.4 (a post-update read of Q[0]
    # would give max(2.3, 2) = 2.3); Q[0,1] stays 2 (masked); Q[1,0] = 1.
    expected = torch.tensor([[2.3, 2.0], [1.0, 2.4]], dtype=dtype)
    torch.testing.assert_close(q.values, expected)
    assert q.values.shape == (2, 2) and q.values.numel() == 4
    # The masked env's write went to the trash slot, which is outside `values`.
    assert q.storage.numel() == 5 and q.storage[4].item() != 0.0
    assert q.values.data_ptr() == q.storage.data_ptr()
    assert _scratch_is_clean(q)


def test_masked_updates_never_leak_through_the_trash_slot():
    q = QTable(3, 2)
    for k in range(5):
        s, a, r, s2, term, _ = _tensors([(k % 3, k % 2, 50.0 + k, 0, F, F)] * 4)
        q.update(s, a, r, s2, term, torch.zeros(4, dtype=torch.bool), alpha=0.3, gamma=1.0)
    assert not q.values.any()
    assert _scratch_is_clean(q)
    # A masked env sharing (s, a) with a learning env does not dilute the learner's target.
    s, a, r, s2, term, learn = _tensors([(1, 1, 10.0, 0, T, T), (1, 1, -99.0, 0, T, F)])
    q.update(s, a, r, s2, term, learn, alpha=1.0, gamma=1.0)
    assert q.values[1, 1].item() == 10.0
    assert q.values.count_nonzero().item() == 1


def test_learn_mask_none_means_all_learn_and_dtype_of_rewards_is_cast():
    q = QTable(2, 3, dtype=torch.float64)
    s, a, r, s2, term, _ = _tensors([(0, 2, 1.0, 1, T, T), (1, 0, 2.0, 0, T, T)])
    q.update(s, a, r, s2, term, None, alpha=0.5, gamma=1.0)
    assert q.values.tolist() == [[0.0, 0.0, 0.5], [1.0, 0.0, 0.0]]


def _reference_update(values, rows, alpha, gamma):
    """Plain-Python SPEC 7 batched update in float64."""
    pre = [list(map(float, row)) for row in values.tolist()]
    targets: dict[tuple[int, int], list[float]] = {}
    for s, a, r, s2, term, learn in rows:
        if learn:
            t = r + (0.0 if term else gamma * max(pre[s2]))
            targets.setdefault((s, a), []).append(t)
    out = [row[:] for row in pre]
    for (s, a), ts in targets.items():
        out[s][a] = pre[s][a] + alpha * (sum(ts) / len(ts) - pre[s][a])
    return torch.tensor(out, dtype=torch.float64)


@settings(max_examples=150, deadline=None)
@given(
    n=st.integers(1, 6),
    a=st.integers(1, 4),
    batch=st.integers(1, 40),
    alpha=st.sampled_from([0.1, 0.5, 1.0]),
    gamma=st.sampled_from([0.0, 0.9, 1.0]),
    seed=st.integers(0, 2**31 - 1),
)
def test_update_matches_plain_reference(n, a, batch, alpha, gamma, seed):
    g = torch.Generator().manual_seed(seed)
    q = QTable(n, a, dtype=torch.float64)
    for _ in range(3):  # several ticks, so later ones start from a non-trivial table
        rows = list(
            zip(
                torch.randint(0, n, (batch,), generator=g).tolist(),
                torch.randint(0, a, (batch,), generator=g).tolist(),
                (torch.randint(-10, 11, (batch,), generator=g) / 2).tolist(),
                torch.randint(0, n, (batch,), generator=g).tolist(),
                (torch.rand(batch, generator=g) < 0.3).tolist(),
                (torch.rand(batch, generator=g) < 0.7).tolist(),
                strict=True,
            )
        )
        expected = _reference_update(q.values, rows, alpha, gamma)
        s, act, r, s2, term, learn = _tensors(rows)
        q.update(s, act, r.double(), s2, term, learn, alpha=alpha, gamma=gamma)
        torch.testing.assert_close(q.values, expected, rtol=1e-12, atol=1e-12)
        assert _scratch_is_clean(q)


def test_update_is_deterministic_across_thread_counts():
    g = torch.Generator().manual_seed(3)
    b = 20000
    args = (
        torch.randint(0, 3, (b,), generator=g),
        torch.randint(0, 2, (b,), generator=g),
        torch.randn(b, generator=g) * 100,
        torch.randint(0, 30, (b,), generator=g),
        torch.rand(b, generator=g) < 0.2,
        torch.rand(b, generator=g) < 0.8,
    )
    start = torch.rand(30, 4, generator=g)
    threads = torch.get_num_threads()
    results = []
    try:
        for t in (1, 4):
            torch.set_num_threads(t)
            for _ in range(2):
                q = QTable(30, 4)
                q.values.copy_(start)
                q.update(*args, alpha=0.1, gamma=0.9)
                results.append(q.values.clone())
    finally:
        torch.set_num_threads(threads)
    assert all(torch.equal(results[0], r) for r in results[1:])


def test_update_runs_under_torch_deterministic_mode():
    was = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(True)
    try:
        q = QTable(2, 2)
        s, a, r, s2, term, learn = _tensors([(0, 0, 1.0, 1, F, T), (0, 0, 3.0, 1, F, T)])
        q.update(s, a, r, s2, term, learn, alpha=0.5, gamma=1.0)
        assert q.values[0, 0].item() == 1.0
    finally:
        torch.use_deterministic_algorithms(was)


def test_greedy_takes_the_first_maximum():
    q = QTable(3, 3)
    q.values.copy_(torch.tensor([[0.0, 0.0, 0.0], [1.0, 3.0, 3.0], [-1.0, -2.0, -0.5]]))
    assert q.greedy(torch.tensor([0, 1, 2, 1])).tolist() == [0, 1, 2, 1]


def test_epsilon_greedy_draw_order_and_determinism():
    q = QTable(4, 5)
    q.values.copy_(torch.arange(20, dtype=torch.float32).view(4, 5).flip(1))  # greedy = 0
    q.values[2, 3] = 100.0  # greedy(2) = 3
    states = torch.tensor([0, 1, 2, 3, 2, 2, 1, 0] * 8)
    b = states.numel()
    greedy = q.greedy(states)
    for eps in (0.0, 0.3, 1.0, torch.linspace(0, 1, b)):
        g1, g2 = MTState(11), MTState(11)
        act1 = q.epsilon_greedy(states, eps, g1)
        act2 = q.epsilon_greedy(states, eps, g2)
        assert torch.equal(act1, act2)
        # A replay of the documented draws: u first, then r.
        ref = MTState(11)
        u, r = ref.uniform(b), ref.below(5, b)
        assert torch.equal(act1, torch.where(u < eps, r, greedy))
        assert np.array_equal(g1.key, ref.key) and g1.pos[0] == ref.pos[0]  # nothing else drawn
        if isinstance(eps, float) and eps == 0.0:
            assert torch.equal(act1, greedy)
        if isinstance(eps, float) and eps == 1.0:
            assert torch.equal(act1, r)
    # The stream advances by the same amount whatever epsilon is.
    ga, gb = MTState(5), MTState(5)
    q.epsilon_greedy(states, 0.0, ga)
    q.epsilon_greedy(states, 1.0, gb)
    assert np.array_equal(ga.key, gb.key) and ga.pos[0] == gb.pos[0]


def test_table_bytes_and_check_table_fits():
    assert table_bytes(10, 5) == (50 + 1) * 4
    assert table_bytes(10, 5, torch.float64) == (50 + 1) * 8
    assert footprint_bytes(10, 5) == 3 * table_bytes(10, 5)
    assert check_table_fits(10, 5, limit_bytes=3 * 51 * 4) == 3 * 51 * 4
    with pytest.raises(TableTooLarge):
        check_table_fits(10, 5, limit_bytes=3 * 51 * 4 - 1)
    assert table_bytes(10**12, 5) == (5 * 10**12 + 1) * 4  # exact Python int
    with pytest.raises(ValueError):
        table_bytes(0, 5)
    with pytest.raises(ValueError):
        table_bytes(10, 5, torch.float16)


def test_huge_table_is_rejected_before_allocating(monkeypatch):
    def no_alloc(*args, **kwargs):
        raise AssertionError("allocated before the size check")

    monkeypatch.setattr(torch, "zeros", no_alloc)
    with pytest.raises(TableTooLarge) as info:
        check_table_fits(10**12, 5)
    msg = str(info.value)
    assert "GiB" in msg and "\n" not in msg and "1000000000000 states" in msg
    assert f"{3 * table_bytes(10**12, 5) / GIB:.2f} GiB" in msg
    assert "half the physical memory" in msg
    assert isinstance(info.value, MemoryError)
    with pytest.raises(TableTooLarge, match="GiB"):
        QTable(10**12, 5)
    with pytest.raises(TableTooLarge, match=r"limit of 0\.00 GiB"):
        QTable(100, 5, limit_bytes=1000)


def test_state_dict_round_trip_and_mean_abs_change():
    q = QTable(3, 2)
    before = q.snapshot()
    q.values.copy_(torch.tensor([[1.0, -1.0], [0.0, 2.0], [0.5, 0.0]]))
    assert q.mean_abs_change(before) == pytest.approx(4.5 / 6)
    assert q.state_dict()["values"] is q.values
    saved = {"values": q.values.clone()}
    other = QTable(3, 2)
    other.load_state_dict(saved)
    assert torch.equal(other.values, q.values)
    with pytest.raises(ValueError, match="shape"):
        QTable(4, 2).load_state_dict(saved)
    assert q.nbytes == 7 * 4


def test_mean_abs_change_over_several_chunks(monkeypatch):
    import hybridq.learning.qtable as qt

    monkeypatch.setattr(qt, "_MEAN_ABS_CHUNK", 7)
    q = QTable(10, 3)
    before = torch.randn(10, 3, generator=torch.Generator().manual_seed(0))
    assert q.mean_abs_change(before) == pytest.approx(before.abs().mean().item(), rel=1e-6)


def test_epsilon_at_endpoints_and_clamping():
    assert epsilon_at(0, 1.0, 0.2, 10000) == 1.0
    assert epsilon_at(10000, 1.0, 0.2, 10000) == pytest.approx(0.2)
    assert epsilon_at(25000, 1.0, 0.2, 10000) == pytest.approx(0.2)
    assert epsilon_at(5000, 1.0, 0.25, 10000) == pytest.approx(0.5)  # geometric midpoint
    n = torch.tensor([0, 5000, 10000, 20000])
    out = epsilon_at(n, 1.0, 0.25, 10000)
    assert out.dtype == torch.float64
    torch.testing.assert_close(out, torch.tensor([1.0, 0.5, 0.25, 0.25], dtype=torch.float64))
    assert epsilon_at(3, 0.0, 0.0, 10) == 0.0
    with pytest.raises(ValueError):
        epsilon_at(0, 1.0, 0.2, 0)


@pytest.mark.parametrize("eps_start,eps_end,episodes", [(1.0, 0.2, 10000), (0.8, 0.05, 5000)])
def test_epsilon_at_equals_the_reports_per_episode_decay(eps_start, eps_end, episodes):
    decay = (eps_end / eps_start) ** (1 / episodes)
    for n in (0, 1, 2, 17, episodes // 3, episodes - 1, episodes):
        assert math.isclose(
            epsilon_at(n, eps_start, eps_end, episodes), eps_start * decay**n, rel_tol=1e-9
        )
    # Tensor form agrees with the scalar form.
    ns = torch.arange(0, episodes + 1, 97)
    ref = torch.tensor(
        [epsilon_at(int(k), eps_start, eps_end, episodes) for k in ns], dtype=torch.float64
    )
    torch.testing.assert_close(epsilon_at(ns, eps_start, eps_end, episodes), ref)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.complex64])
@pytest.mark.parametrize("n", [10, 3 << 20])  # calloc'd, and an anonymous mapping (>= 4 MiB)
def test_lazy_zeros_are_writable_zeros_of_the_dtype(n, dtype):
    t = lazy_zeros(n, dtype)
    assert t.shape == (n,) and t.dtype == dtype and not bool(t.any())
    t[n // 2] = 3
    t[-1] += 1
    assert int((t != 0).sum()) == 2 and t.real[n // 2] == 3 and t.clone().real[-1] == 1
    assert torch.equal(torch.from_numpy(t.numpy().copy()), t)
