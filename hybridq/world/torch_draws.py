"""torch's CPU generator advanced in compiled code: the numbers `torch.rand` and
`torch.randint` would draw, bit for bit, without their per-call cost (at B=1024 the training
tick's two draws took ~30 us of a ~250 us tick here; in the kernel they take ~10 us).

torch's CPU generator is MT19937. `torch.rand(n)` (float32) takes one 32-bit word per number,
`(word & 0xFFFFFF) * 2**-24`, and `torch.randint(0, k, (n,))` takes `word % k` (for k up to
`MAX_RANGE`), in order. `get_state()` holds the engine in torch's legacy layout: the seed, the
words left before the next twist, the index of the next word and the 624 words (one per 8
bytes; offsets `LEFT_AT`, `NEXT_AT`, `WORDS_AT`). `TorchDraws` copies that state into a buffer,
the kernels draw from it (`fill_uniform`, `fill_below`) and the buffer is set back: the
generator then stands where torch's own calls would have left it. `tests/test_torch_draws.py`
checks the numbers and the states against torch.
"""

from __future__ import annotations

import numpy as np
import torch

from hybridq.world.kernels import FusedUnavailable, jit, jit_inline

MT_N, MT_M = 624, 397
MAX_RANGE = 2**28 - 1  # the largest k for which `torch.randint(0, k)` is `word % k` (measured)
# byte offsets in `torch.Generator.get_state()` (CPUGeneratorImplStateLegacy): uint64 seed,
# int32 left, int32 seeded, uint64 next, uint64 state[624], then the normal-sample cache
LEFT_AT, NEXT_AT, WORDS_AT = 8, 16, 24
STATE_BYTES = 5056


@jit
def _twist(words):
    """MT19937's next block of 624 words, in place (the words are stored one per uint64)."""
    upper, lower = np.uint64(0x80000000), np.uint64(0x7FFFFFFF)
    one, matrix = np.uint64(1), np.uint64(0x9908B0DF)
    for i in range(MT_N - MT_M):
        y = (words[i] & upper) | (words[i + 1] & lower)
        words[i] = words[i + MT_M] ^ (y >> one) ^ (matrix if y & one else np.uint64(0))
    for i in range(MT_N - MT_M, MT_N - 1):
        y = (words[i] & upper) | (words[i + 1] & lower)
        words[i] = words[i + MT_M - MT_N] ^ (y >> one) ^ (matrix if y & one else np.uint64(0))
    y = (words[MT_N - 1] & upper) | (words[0] & lower)
    words[MT_N - 1] = words[MT_M - 1] ^ (y >> one) ^ (matrix if y & one else np.uint64(0))


@jit_inline
def _temper(y):
    y ^= y >> np.uint64(11)
    y ^= (y << np.uint64(7)) & np.uint64(0x9D2C5680)
    y ^= (y << np.uint64(15)) & np.uint64(0xEFC60000)
    y ^= y >> np.uint64(18)
    return y & np.uint64(0xFFFFFFFF)


@jit_inline
def remainder(w, k, inv):
    """`w % k` for 0 <= w < 2**32 and 0 < k <= `MAX_RANGE`, `inv` = 1.0 / k: through a float
    quotient (an integer division took ~10 ns here). The quotient could come out one low where
    w is a multiple of k (a rounding of the product); no word here showed it, but the checks
    cost nothing next to the draw."""
    r = w - np.int64(w * inv) * k
    if r < 0:
        r += k
    elif r >= k:
        r -= k
    return r


@jit
def fill_uniform(words, left, nxt, out):
    """`torch.rand(n)` into the 1-D float32 `out`: `(word & 0xFFFFFF) * 2**-24`. (`left`,
    `nxt`: the engine's counters, one-element arrays, kept in locals meanwhile: through the
    arrays, which share the state's buffer with `words`, a draw took ~80 ns.)"""
    n_left, n_next = np.int64(left[0]), np.int64(nxt[0])
    scale = np.float32(2.0**-24)
    for i in range(out.shape[0]):
        n_left -= 1
        if n_left == 0:  # as torch's mt19937::operator(): twist when no word is left
            _twist(words)
            n_left, n_next = MT_N, 0
        out[i] = np.float32(_temper(words[n_next]) & np.uint64(0xFFFFFF)) * scale
        n_next += 1
    left[0], nxt[0] = n_left, n_next


@jit
def fill_below(words, left, nxt, k, out):
    """`torch.randint(0, k, (n,))` into the 1-D int64 `out`: `word % k`, for 0 < k <= `MAX_RANGE`
    (torch draws larger ranges otherwise)."""
    n_left, n_next = np.int64(left[0]), np.int64(nxt[0])
    inv = 1.0 / k
    for i in range(out.shape[0]):
        n_left -= 1
        if n_left == 0:
            _twist(words)
            n_left, n_next = MT_N, 0
        out[i] = remainder(np.int64(_temper(words[n_next])), k, inv)
        n_next += 1
    left[0], nxt[0] = n_left, n_next


_checked = False


def check_torch_generator() -> None:
    """Raise `FusedUnavailable` unless this torch's CPU generator draws what this module draws
    (its numbers and its state, across a twist): checked once per process, before a fused
    backend relies on it (the layout is torch's, stable for years, but not a promise)."""
    global _checked
    if _checked:
        return
    theirs, mine = torch.Generator().manual_seed(12345), torch.Generator().manual_seed(12345)
    u, r = torch.rand(700, generator=theirs), torch.randint(0, 5, (9,), generator=theirs)
    try:
        draws = TorchDraws(mine)
    except ValueError as exc:
        raise FusedUnavailable(f"{exc} (torch {torch.__version__}): use backend=torch") from None
    my_u, my_r = np.empty(700, np.float32), np.empty(9, np.int64)
    fill_uniform(*draws.arrays, my_u)
    fill_below(*draws.arrays, 5, my_r)
    draws.push()
    same = np.array_equal(my_u, u.numpy()) and np.array_equal(my_r, r.numpy())
    if not (same and torch.equal(mine.get_state(), theirs.get_state())):
        raise FusedUnavailable(
            f"torch {torch.__version__}'s CPU generator does not draw as the fused backend's "
            "kernels do (world/torch_draws.py): use backend=torch"
        )
    _checked = True


class TorchDraws:
    """A generator's state as arrays the kernels draw from: `pull` before, `push` after."""

    def __init__(self, generator: torch.Generator) -> None:
        self.generator = generator
        self._state = torch.empty(STATE_BYTES, dtype=torch.uint8)
        buf = self._state.numpy()
        self.words = buf[WORDS_AT : WORDS_AT + 8 * MT_N].view(np.uint64)
        self.left = buf[LEFT_AT : LEFT_AT + 4].view(np.int32)
        self.next = buf[NEXT_AT : NEXT_AT + 8].view(np.uint64)
        self.pull()
        if not (0 < int(self.left[0]) <= MT_N and int(self.next[0]) <= MT_N):
            raise ValueError("not a torch CPU generator state this module knows")

    def pull(self) -> None:
        """Copy the generator's state in (it may have drawn since the last `push`)."""
        state = self.generator.get_state()
        if state.numel() != STATE_BYTES:
            raise ValueError(f"torch generator state of {state.numel()} bytes, not {STATE_BYTES}")
        self._state.copy_(state)

    def push(self) -> None:
        """Set the generator to the state the kernels left (as torch's own draws would)."""
        self.generator.set_state(self._state)

    @property
    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.words, self.left, self.next


class GeneratorDraws:
    """A torch generator and the compiled draws' copy of its state (`TorchDraws`), copied in
    only when the generator may have changed since the kernels last set it.

    `get_state()` costs ~7 us alone and ~20 us between two ticks here (it makes a new tensor):
    at B=1 one pull was a fifth of a training tick, at B=1024 two were a tenth. The kernels'
    draws are set back into torch after each call (`TorchDraws.push`), so the generator reads
    as it should at any time; what may change it is someone drawing from it, seeding it or
    setting its state, all through `generator`, which therefore counts as a change: the next
    `draws()` copies the state in again. Draw from the generator through `generator` each
    time, not through a reference kept from before a kernel drew from it.
    """

    def __init__(self, generator: torch.Generator) -> None:
        self._generator = generator
        self._draws: TorchDraws | None = None
        self._current = False  # `_draws` holds the generator's state (nothing changed it since)

    @property
    def generator(self) -> torch.Generator:
        """The torch generator (handed out: it may change, so the next `draws()` pulls)."""
        self._current = False
        return self._generator

    def draws(self) -> TorchDraws:
        """The state to draw from in compiled code (`push` it after drawing)."""
        if not self._current:
            self._draws = pulled(self._draws, self._generator)
            self._current = True
        return self._draws


def pulled(draws: TorchDraws | None, generator: torch.Generator) -> TorchDraws:
    """`draws` holding `generator`'s state now (`pull`; it may have drawn elsewhere since), or
    a new `TorchDraws` where `draws` is None or of another generator."""
    if draws is None or draws.generator is not generator:
        return TorchDraws(generator)
    draws.pull()
    return draws


__all__ = [
    "MAX_RANGE",
    "GeneratorDraws",
    "TorchDraws",
    "check_torch_generator",
    "fill_below",
    "fill_uniform",
    "pulled",
    "remainder",
]
