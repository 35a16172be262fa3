"""The counter-based draws of stochastic movers in plain Python: the twin of
`world/draws.py`'s compiled `counter_draw`, `uniform_index` and `below_threshold`, for the
plain-Python reference (which shares no kernel code). No caller yet: the stochastic movers to
come draw with them.

A draw is 64 bits hashed from (key, stream, env, episode, step, slot): splitmix64's finaliser
chained over the fields, `x = mix((x ^ field) + GOLDEN)` from `x = key`, mod 2**64. It depends
on no shared state, so a tick's draws do not depend on the order or the threads they are made
in, and an episode's draws can be made again from its fields alone.
"""

from __future__ import annotations

MASK64 = 2**64 - 1
GOLDEN = 0x9E3779B97F4A7C15
THRESHOLD_BITS = 24  # `below_threshold` compares the draw's top 24 bits


def mix(z: int) -> int:
    """splitmix64's finaliser of the 64-bit `z`."""
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & MASK64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & MASK64
    return z ^ (z >> 31)


def counter_draw(key: int, stream: int, env: int, episode: int, step: int, slot: int) -> int:
    """64 random bits for the fields: `key` any integer (taken mod 2**64), the others
    non-negative and below 2**63 (`ValueError` otherwise)."""
    x = int(key) & MASK64
    for name, field in (
        ("stream", stream), ("env", env), ("episode", episode), ("step", step), ("slot", slot),
    ):  # fmt: skip
        field = int(field)
        if not 0 <= field < 2**63:
            raise ValueError(f"counter_draw: {name} {field} is not in 0..2**63-1")
        x = mix(((x ^ field) + GOLDEN) & MASK64)
    return x


def uniform_index(z: int, k: int) -> int:
    """A uniform index in 0..k-1 from the draw `z`, for 0 < k < 2**32: `((z >> 32) * k) >> 32`."""
    if not 0 < k < 2**32:
        raise ValueError(f"uniform_index: k {k} is not in 1..2**32-1")
    return ((z >> 32) * k) >> 32


def threshold_of(p: float) -> int:
    """The integer threshold of probability `p` in [0, 1]: `round(p * 2**24)`."""
    if not 0.0 <= p <= 1.0:
        raise ValueError(f"threshold_of: probability {p} is not in [0, 1]")
    return round(p * 2**THRESHOLD_BITS)


def below_threshold(z: int, threshold: int) -> bool:
    """True with probability `threshold / 2**24`: the draw's top 24 bits below `threshold`."""
    return (z >> (64 - THRESHOLD_BITS)) < threshold


__all__ = ["below_threshold", "counter_draw", "mix", "threshold_of", "uniform_index"]
