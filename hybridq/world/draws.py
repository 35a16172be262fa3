"""hybridq's random numbers: the MT19937 stream the world and the training loop draw from, and
the counter-based draws for stochastic movers.

`MTState` is an MT19937 state hybridq owns (624 words and a position, numpy's public layout),
seeded as torch seeds its CPU generator: `init_genrand(seed mod 2**64 & 0xFFFFFFFF)`. It draws
the numbers `torch.rand` and `torch.randint` gave from such a generator, in the same order:
`(word & 0xFFFFFF) * 2**-24` as float32 (`fill_uniform`) and `word % k` (`fill_below`), one
32-bit word each. The compiled kernels draw from its arrays in place: a reset's count of draws
is known only inside the kernel, and drawing there is faster than through numpy's `MT19937`
(docs/performance.md). The torch paths draw from the same
arrays through `MTState.uniform` / `MTState.below`. `tests/test_draws.py` compares the numbers
with torch's and with numpy's `MT19937`.

The stochastic movers draw counter-based numbers instead: each env's episode key
(`WorldState.draw_key`: set by `World.seed`, `next_key` at each reset) hashed with the
tick and the mover slot (`tick_draw`, splitmix64's finaliser chained over the fields): a draw
that depends on no shared state, so on no thread count or order, and a checkpoint holds the
keys. `maps/counter_draws.py` is the plain-Python twin, for the reference.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from hybridq.maps.counter_draws import as_signed, env_key
from hybridq.world.kernels import jit, jit_inline

MT_N, MT_M = 624, 397
MAX_RANGE = 2**28 - 1  # the largest k `fill_below` takes (its remainder is tested exact up to it)
SEED_RANGE = (-(2**63), 2**64 - 1)  # the seeds `MTState.seed` takes (torch.manual_seed's range)


@jit
def _twist(key):
    """MT19937's next block of 624 words, in place (uint32 `key`)."""
    upper, lower = np.uint64(0x80000000), np.uint64(0x7FFFFFFF)
    one, matrix = np.uint64(1), np.uint64(0x9908B0DF)
    for i in range(MT_N - MT_M):
        y = (np.uint64(key[i]) & upper) | (np.uint64(key[i + 1]) & lower)
        key[i] = np.uint64(key[i + MT_M]) ^ (y >> one) ^ (matrix if y & one else np.uint64(0))
    for i in range(MT_N - MT_M, MT_N - 1):
        y = (np.uint64(key[i]) & upper) | (np.uint64(key[i + 1]) & lower)
        key[i] = (
            np.uint64(key[i + MT_M - MT_N]) ^ (y >> one) ^ (matrix if y & one else np.uint64(0))
        )
    y = (np.uint64(key[MT_N - 1]) & upper) | (np.uint64(key[0]) & lower)
    key[MT_N - 1] = np.uint64(key[MT_M - 1]) ^ (y >> one) ^ (matrix if y & one else np.uint64(0))


@jit_inline
def _temper(word):
    y = np.uint64(word)
    y ^= y >> np.uint64(11)
    y ^= (y << np.uint64(7)) & np.uint64(0x9D2C5680)
    y ^= (y << np.uint64(15)) & np.uint64(0xEFC60000)
    y ^= y >> np.uint64(18)
    return y & np.uint64(0xFFFFFFFF)


@jit_inline
def remainder(w, k, inv):
    """`w % k` for 0 <= w < 2**32 and 0 < k <= `MAX_RANGE`, `inv` = 1.0 / k: through a float
    quotient (cheaper than an integer division). The quotient could come out one low where
    w is a multiple of k (a rounding of the product); no word here showed it, but the checks
    cost nothing next to the draw."""
    r = w - np.int64(w * inv) * k
    if r < 0:
        r += k
    elif r >= k:
        r -= k
    return r


@jit
def fill_uniform(key, pos, out):
    """Uniform float32 in [0, 1) into the 1-D `out`, `(word & 0xFFFFFF) * 2**-24` per word
    (`torch.rand`'s numbers). `key`, `pos`: an `MTState`'s arrays (the position kept in a
    local meanwhile: through the array each draw is a memory round trip)."""
    p = np.int64(pos[0])
    scale = np.float32(2.0**-24)
    for i in range(out.shape[0]):
        if p >= MT_N:  # as numpy's mt19937_next: twist when no word is left
            _twist(key)
            p = 0
        out[i] = np.float32(_temper(key[p]) & np.uint64(0xFFFFFF)) * scale
        p += 1
    pos[0] = p


@jit
def fill_below(key, pos, k, out):
    """Integers `word % k` in 0..k-1 into the 1-D int64 `out` (`torch.randint(0, k)`'s numbers),
    for 0 < k <= `MAX_RANGE`."""
    p = np.int64(pos[0])
    inv = 1.0 / k
    for i in range(out.shape[0]):
        if p >= MT_N:
            _twist(key)
            p = 0
        out[i] = remainder(np.int64(_temper(key[p])), k, inv)
        p += 1
    pos[0] = p


class MTState:
    """An MT19937 state: `key` (uint32 `[624]`) and `pos` (int64 `[1]`, the next word; 624:
    twist first), numpy's `MT19937.state` layout. The kernels draw from `arrays` in place."""

    def __init__(self, seed: int = 0) -> None:
        self.key = np.zeros(MT_N, dtype=np.uint32)
        self.pos = np.zeros(1, dtype=np.int64)
        self.seed(seed)

    def seed(self, seed: int) -> None:
        """Seed as `torch.Generator.manual_seed(seed)` does: MT19937's `init_genrand` of
        `seed mod 2**64`'s low 32 bits (numpy's legacy seeding is that `init_genrand`)."""
        seed = int(seed)
        if not SEED_RANGE[0] <= seed <= SEED_RANGE[1]:
            raise ValueError(f"seed {seed} is outside [{SEED_RANGE[0]}, {SEED_RANGE[1]}]")
        _, key, pos, *_ = np.random.RandomState(seed & 0xFFFFFFFF).get_state(legacy=True)
        self.key[:] = key
        self.pos[0] = pos

    @property
    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """`(key, pos)`, the arguments the kernels draw with."""
        return self.key, self.pos

    def uniform(self, n: int) -> torch.Tensor:
        """`n` float32 uniforms in [0, 1) (`fill_uniform`), as a tensor."""
        out = np.empty(int(n), dtype=np.float32)
        fill_uniform(self.key, self.pos, out)
        return torch.from_numpy(out)

    def below(self, k: int, n: int) -> torch.Tensor:
        """`n` int64 integers in 0..k-1 (`fill_below`), as a tensor."""
        if not 0 < int(k) <= MAX_RANGE:
            raise ValueError(f"k must be in 1..{MAX_RANGE}, not {k}")
        out = np.empty(int(n), dtype=np.int64)
        fill_below(self.key, self.pos, int(k), out)
        return torch.from_numpy(out)

    def state_dict(self) -> dict[str, Any]:
        """The state as a checkpoint holds it: `mt_key` (int64 tensor `[624]`), `mt_pos`."""
        return {"mt_key": torch.from_numpy(self.key.astype(np.int64)), "mt_pos": int(self.pos[0])}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Set the state from `state_dict()`'s dict; `ValueError` if it is not one."""
        if not isinstance(state, dict):
            raise ValueError(f"not an MT19937 state: a {type(state).__name__}")
        try:
            key, pos = torch.as_tensor(state["mt_key"]), int(state["mt_pos"])
        except (KeyError, TypeError, ValueError, RuntimeError) as exc:
            raise ValueError(f"not an MT19937 state ({exc})") from None
        if key.dtype.is_floating_point or tuple(key.shape) != (MT_N,):
            raise ValueError(f"MT19937 key of {key.dtype} {tuple(key.shape)}, not {MT_N} integers")
        words = key.numpy().astype(np.int64)
        if (words < 0).any() or (words >= 2**32).any() or not words.any():
            raise ValueError("MT19937 key words outside 0..2**32-1, or all zero")
        if not 0 <= pos <= MT_N:
            raise ValueError(f"MT19937 position {pos} outside 0..{MT_N}")
        self.key[:] = words
        self.pos[0] = pos

    def copy(self) -> MTState:
        """An independent state standing where this one stands."""
        twin = MTState()
        twin.key[:], twin.pos[:] = self.key, self.pos
        return twin


# -- counter-based draws (stochastic movers) -----------------------------------------------

GOLDEN = np.uint64(0x9E3779B97F4A7C15)


@jit_inline
def _mix(z):
    """splitmix64's finaliser of the uint64 `z`."""
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return z ^ (z >> np.uint64(31))


@jit_inline
def _absorb(x, field):
    return _mix((x ^ np.uint64(field)) + GOLDEN)


@jit_inline
def next_key(key):
    """The key of an env's next episode, as an int64 (the state tensor's dtype)."""
    return np.int64(_absorb(np.uint64(key), 0xE915))


@jit_inline
def tick_draw(key, step, slot):
    """64 random bits (uint64) for mover `slot` at tick `step` of the episode of key `key`."""
    return _absorb(_absorb(np.uint64(key), step), slot)


@jit_inline
def uniform_index(z, k):
    """A uniform index in 0..k-1 (int64) from the draw `z`, for 0 < k < 2**32: the top 32 bits
    scaled, `((z >> 32) * k) >> 32` (exact: the product stays below 2**64)."""
    return np.int64(((np.uint64(z) >> np.uint64(32)) * np.uint64(k)) >> np.uint64(32))


@jit_inline
def below_threshold(z, threshold):
    """True with probability `threshold / 2**24` from the draw `z`: its low 24 bits below the
    integer `threshold` (0..2**24; `maps.counter_draws.threshold_of(p)` makes one)."""
    return (np.uint64(z) & np.uint64(0xFFFFFF)) < np.uint64(threshold)


def episode_keys(seed: int, n: int) -> torch.Tensor:
    """The draw keys `[n]` (int64) of envs 0..n-1 after `World.seed(seed)`
    (`maps/counter_draws.py` `env_key`, once per seeding: no kernel needed)."""
    return torch.tensor([as_signed(env_key(seed, b)) for b in range(n)], dtype=torch.int64)


__all__ = [
    "MAX_RANGE",
    "MT_N",
    "SEED_RANGE",
    "MTState",
    "below_threshold",
    "episode_keys",
    "fill_below",
    "fill_uniform",
    "next_key",
    "remainder",
    "tick_draw",
    "uniform_index",
]
