"""Numba plumbing of the compiled kernels (`world/fused_step.py`, `learning/fused_tick.py`,
`learning/fused_greedy.py`).

A kernel with a per-env loop is compiled once, with that loop as a `prange` (`jit_parallel`),
and called through numba's dispatcher on `max_threads(B)` threads: torch's count
(`num_threads`) for batches of at least `PARALLEL_MIN_ENVS` envs, else one. Each env writes
only its own entries, so the results do not depend on the thread count.

The greedy evaluation's kernel is the one exception (`SerialOrParallel`): it has a serial and a
parallel compilation, and `max_threads(B)` picks which one a call runs (and so which one a run
compiles). Its serial form runs as fast on one thread and compiles in a third of the time,
where the training tick's parallel form runs several times faster than its serial one even on
one thread (figures in docs/performance.md).
"""

from __future__ import annotations

import hashlib
import os
import threading
import time
import types
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import torch

try:  # numba is a dependency; without it `backend=torch` still works
    import numba
except ImportError:  # pragma: no cover - exercised only where numba is missing
    numba = None


PACKAGE = Path(__file__).resolve().parents[1]
STAMP = PACKAGE / "__pycache__" / "kernel-sources.sha256"


def kernel_sources_digest(package: Path = PACKAGE) -> str:
    """A digest of the package's modules that compile kernels (those that mention `jit`)."""
    digest = hashlib.sha256()
    for path in sorted(package.rglob("*.py")):
        text = path.read_bytes()
        if b"jit" in text:
            digest.update(path.relative_to(package).as_posix().encode() + b"\0" + text)
    return digest.hexdigest()


def drop_stale_kernels(package: Path = PACKAGE) -> bool:
    """Delete numba's cached kernels beside the package's modules when a kernel module changed
    since they were compiled; whether it did. numba checks a cached kernel against its own
    file only, so a kernel would otherwise keep an edited rule it inlines from another module
    (`world/movers.py` into `world/fused_step.py`): after a `git pull` in a checkout, wrong
    numbers. Nothing where the package folder is read-only (numba then caches elsewhere)."""
    stamp = package / "__pycache__" / STAMP.name
    digest = kernel_sources_digest(package)
    try:
        if stamp.read_text() == digest:
            return False
    except OSError:
        pass
    try:
        for cached in [*package.rglob("*.nbi"), *package.rglob("*.nbc")]:
            cached.unlink(missing_ok=True)
        stamp.parent.mkdir(exist_ok=True)
        fresh = stamp.with_suffix(f".{os.getpid()}")
        fresh.write_text(digest)
        fresh.replace(stamp)
    except OSError:
        return False
    return True


if numba is not None:
    drop_stale_kernels()


class FusedUnavailable(RuntimeError):
    """The fused tick cannot run this setup (numba missing, or a custom encoder/agent)."""


def jit(fn):
    """`numba.njit` (cached, no GIL); the plain function where numba is missing."""
    return numba.njit(cache=True, nogil=True)(fn) if numba is not None else fn


def jit_inline(fn):
    """`jit`, inlined into its callers at numba IR level."""
    if numba is None:
        return fn
    return numba.njit(cache=True, nogil=True, inline="always")(fn)


def jit_parallel(fn):
    """`jit` with `prange` loops run on `numba.get_num_threads()` threads (set by
    `use_threads`): one compilation for every thread count."""
    if numba is None:
        return fn
    return numba.njit(cache=True, nogil=True, parallel=True)(fn)


prange = numba.prange if numba is not None else range


class SerialOrParallel:
    """`fn` (with a `prange` loop over envs) compiled as `serial` (`jit`) and as `parallel`
    (`jit_parallel`), each only when first called or loaded: `for_envs(B)` is the one a batch of
    B envs runs, the parallel one where `max_threads(B) > 1`. Saves the first run after an
    install 7-8 s of its 30-40 s of compiling (docs/performance.md)."""

    def __init__(self, fn) -> None:
        if numba is None:
            self.serial = self.parallel = fn
            return
        self.serial = numba.njit(cache=True, nogil=True)(fn)
        # numba's cache files are named after the function, not its compile flags
        twin = types.FunctionType(fn.__code__, fn.__globals__, fn.__name__ + "_parallel")
        twin.__qualname__ = fn.__qualname__ + "_parallel"
        twin.__module__ = fn.__module__
        self.parallel = numba.njit(cache=True, nogil=True, parallel=True)(twin)

    def for_envs(self, num_envs: int):
        """The compilation a kernel call over `num_envs` envs runs (`max_threads`)."""
        return self.parallel if max_threads(num_envs) > 1 else self.serial


# Below this many envs a second thread costs more (waking it) than it saves.
PARALLEL_MIN_ENVS = 1024


def max_threads(num_envs: int) -> int:
    """Threads a kernel over `num_envs` envs runs on: torch's count (`num_threads`) for batches
    of at least `PARALLEL_MIN_ENVS` envs, else 1."""
    n = torch.get_num_threads()
    if n <= 1 or num_envs < PARALLEL_MIN_ENVS or numba is None:
        return 1
    return min(n, numba.config.NUMBA_NUM_THREADS)


_numba_threads: dict[int, int] = {}  # calling thread -> the numba thread count set for it
_layer_started = False


def start_numba_threads() -> None:
    """Start numba's threading layer now (once), keeping torch's thread count. Starting it
    (the first load or call of a parallel kernel) sets the OpenMP thread count that torch
    shares (one libgomp) to NUMBA_NUM_THREADS: a run with `num_threads=1` would go on with
    torch on more threads than asked, which waits for a busy core. Called before kernels are
    loaded."""
    global _layer_started
    if _layer_started or numba is None:
        return
    torch_threads = torch.get_num_threads()
    numba.get_num_threads()  # starts the layer
    if torch.get_num_threads() != torch_threads:
        torch.set_num_threads(torch_threads)
    _layer_started = True


def use_threads(num_envs: int) -> None:
    """Set numba's thread count (per calling thread) for a kernel over `num_envs` envs
    (`max_threads`), keeping torch's."""
    if numba is None:
        return
    n = max_threads(num_envs)
    me = threading.get_ident()
    if _numba_threads.get(me) != n:
        start_numba_threads()
        torch_threads = torch.get_num_threads()
        numba.set_num_threads(n)
        if torch.get_num_threads() != torch_threads:  # as starting the layer did
            torch.set_num_threads(torch_threads)
        _numba_threads[me] = n


COMPILING = (
    "loading the compiled kernels (the first run after an install or an update compiles them; "
    "later runs load them from numba's cache)"
)


@contextmanager
def compile_notice(say: Callable[[str], None], after: float = 3.0) -> Iterator[None]:
    """Say `COMPILING` if the block still runs `after` seconds in, and afterwards how long it
    took: loading the kernels from numba's cache is quick, compiling them is slow and silent.
    (Compiling leaves the GIL free in LLVM's calls, so the timer's thread gets to speak.)"""
    t0 = time.perf_counter()
    timer = threading.Timer(after, say, args=(COMPILING,))
    timer.daemon = True
    timer.start()
    try:
        yield
    finally:
        timer.cancel()
    seconds = time.perf_counter() - t0
    if seconds >= after:
        say(f"kernels ready after {seconds:.0f} s")


__all__ = [
    "COMPILING",
    "PARALLEL_MIN_ENVS",
    "FusedUnavailable",
    "SerialOrParallel",
    "compile_notice",
    "jit",
    "jit_inline",
    "jit_parallel",
    "max_threads",
    "numba",
    "prange",
    "start_numba_threads",
    "use_threads",
]
