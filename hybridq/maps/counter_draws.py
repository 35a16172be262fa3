"""The stochastic movers' random draws in plain Python: the twin of `world/draws.py`'s compiled
`env_key`, `next_key`, `tick_draw`, `uniform_index` and `below_threshold`, for the plain-Python
reference and the hindsight yardstick (which share no kernel code).

Each env carries a 64-bit *episode key* (`WorldState.draw_key`): `World.seed(s)` sets env b's to
`env_key(s, b)`, every reset of the env replaces it by `next_key(key)`, and a mover slot's draw
at tick t of the episode is `tick_draw(key, t, slot)`. A draw depends on no shared state, so a
tick's draws do not depend on the order or the threads they are made in, a checkpoint holds
them as the keys, and an episode's mover trajectory can be made again from its key alone.
All arithmetic is mod 2**64, splitmix64's finaliser chained over the fields.
"""

from __future__ import annotations

MASK64 = 2**64 - 1
GOLDEN = 0x9E3779B97F4A7C15
THRESHOLD_BITS = 24  # `below_threshold` compares the draw's low 24 bits


def mix(z: int) -> int:
    """splitmix64's finaliser of the 64-bit `z`."""
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & MASK64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & MASK64
    return z ^ (z >> 31)


def _absorb(x: int, field: int) -> int:
    return mix(((x ^ field) + GOLDEN) & MASK64)


def env_key(seed: int, env: int) -> int:
    """Env `env`'s key after `World.seed(seed)` (any integer seed, taken mod 2**64)."""
    if not 0 <= env < 2**63:
        raise ValueError(f"env_key: env {env} is not in 0..2**63-1")
    return _absorb(_absorb(int(seed) & MASK64, 0x5EED), env)


def next_key(key: int) -> int:
    """The key of an env's next episode."""
    return _absorb(key & MASK64, 0xE915)


def tick_draw(key: int, step: int, slot: int) -> int:
    """64 random bits for mover `slot` at tick `step` of the episode of key `key`."""
    if not (0 <= step < 2**63 and 0 <= slot < 2**63):
        raise ValueError(f"tick_draw: step {step} / slot {slot} is not in 0..2**63-1")
    return _absorb(_absorb(key & MASK64, step), slot)


def uniform_index(z: int, k: int) -> int:
    """A uniform index in 0..k-1 from the draw `z` (its top 32 bits), for 0 < k < 2**32."""
    if not 0 < k < 2**32:
        raise ValueError(f"uniform_index: k {k} is not in 1..2**32-1")
    return ((z >> 32) * k) >> 32


def threshold_of(p: float) -> int:
    """The integer threshold of probability `p` in [0, 1]: `round(p * 2**24)`."""
    if not 0.0 <= p <= 1.0:
        raise ValueError(f"threshold_of: probability {p} is not in [0, 1]")
    return round(p * 2**THRESHOLD_BITS)


def below_threshold(z: int, threshold: int) -> bool:
    """True with probability `threshold / 2**24`: the draw's low 24 bits below `threshold`
    (bits `uniform_index` does not read, so a pause and a walk's move are independent)."""
    return (z & (2**THRESHOLD_BITS - 1)) < threshold


def as_signed(key: int) -> int:
    """A 64-bit key as the int64 a tensor holds."""
    key &= MASK64
    return key - 2**64 if key >= 2**63 else key


__all__ = [
    "as_signed",
    "below_threshold",
    "env_key",
    "mix",
    "next_key",
    "threshold_of",
    "tick_draw",
    "uniform_index",
]
