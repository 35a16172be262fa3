"""Numba plumbing of the compiled kernels (`world/fused_step.py`, `learning/fused_tick.py`).

Each kernel is compiled twice: serial, and with its per-env loop as a `prange` (each env writes
only its own entries, so the results do not depend on the thread count). `KernelChoice` runs,
tick by tick, the variant that measures fastest: the serial kernel, the parallel one on one
thread (for the training tick numba's separate loop-body function measured 2x faster here), or,
with `num_threads` > 1 and B >= `PARALLEL_MIN_ENVS`, the parallel one on all threads, left when
another process holds a core. `DirectCalls` calls a compiled kernel without numba's dispatch.
"""

from __future__ import annotations

import math
import threading
import time
import types
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import torch

try:  # numba is a dependency; without it `backend=torch` still works
    import numba
except ImportError:  # pragma: no cover - exercised only where numba is missing
    numba = None


class FusedUnavailable(RuntimeError):
    """The fused tick cannot run this setup (numba missing, or a custom encoder/agent)."""


def jit(fn):
    """`numba.njit` (cached, no GIL); the plain function where numba is missing."""
    return numba.njit(cache=True, nogil=True)(fn) if numba is not None else fn


if numba is not None:
    from numba.extending import intrinsic

    @intrinsic
    def _int64_pointer(typingctx, address):
        """An int address as a pointer to int64s (LLVM inttoptr)."""
        sig = numba.types.CPointer(numba.types.int64)(numba.types.intp)

        def codegen(context, builder, signature, args):
            return builder.inttoptr(args[0], context.get_value_type(signature.return_type))

        return sig, codegen

    @numba.njit(cache=True, nogil=True, inline="always")
    def int64_array_at(address, n):
        """The `n` int64s at `address` as an array, inside a kernel: a CPU tensor's
        `data_ptr()`, read without making a numpy view of it (`Tensor.numpy()` costs 1-2 us,
        most of what a B=1 `World.step` does besides its kernel). The caller keeps the tensor
        alive and checks that it is int64, contiguous and on the CPU."""
        return numba.carray(_int64_pointer(address), (n,))

else:  # pragma: no cover - without numba no fused step runs (`FusedUnavailable`)
    int64_array_at = None


def jit_inline(fn):
    """`jit`, inlined into its callers at numba IR level."""
    if numba is None:
        return fn
    return numba.njit(cache=True, nogil=True, inline="always")(fn)


def serial_and_parallel(fn) -> dict[bool, object]:
    """`{False: serial, True: parallel}` compilations of `fn`, whose `prange` loops run on
    `numba.get_num_threads()` threads in the parallel one. The parallel copy gets its own name:
    numba's cache files are keyed by function name and signature, not by compile flags."""
    if numba is None:
        return {False: fn, True: fn}
    twin = types.FunctionType(fn.__code__, fn.__globals__, fn.__name__ + "_parallel")
    twin.__qualname__ = twin.__name__
    return {
        False: numba.njit(cache=True, nogil=True)(fn),
        True: numba.njit(cache=True, nogil=True, parallel=True)(twin),
    }


prange = numba.prange if numba is not None else range


# Below this many envs the parallel kernels were slower than the serial ones on this 2-core
# machine (thread wake-ups cost more than the split saves; break-even measured at 768-1024).
PARALLEL_MIN_ENVS = 1024


# True: each tick runs the fastest measured of the kernel variants (`KernelChoice`); False: the
# parallel kernel whenever more than one thread is allowed, else the serial one (tests).
MEASURED_CHOICE = True


def max_threads(num_envs: int) -> int:
    """Threads a tick may use: torch's count (`num_threads`) for batches of at least
    `PARALLEL_MIN_ENVS` envs, else 1."""
    n = torch.get_num_threads()
    if n <= 1 or num_envs < PARALLEL_MIN_ENVS or numba is None:
        return 1
    return min(n, numba.config.NUMBA_NUM_THREADS)


_numba_threads: dict[int, int] = {}  # calling thread -> the numba thread count set for it
_layer_started = False


def start_numba_threads() -> None:
    """Start numba's threading layer now (once), keeping torch's thread count. Starting it
    (the first load or call of a parallel kernel) sets the OpenMP thread count that torch
    shares (one libgomp) to NUMBA_NUM_THREADS: a run with `num_threads=1` went on with torch
    on 2 threads, and with the other core busy a 138 KiB clone at a checkpoint took 5 ms
    instead of 0.05 (OpenMP threads waiting for a core). Called before kernels are loaded."""
    global _layer_started
    if _layer_started or numba is None:
        return
    torch_threads = torch.get_num_threads()
    numba.get_num_threads()  # starts the layer
    if torch.get_num_threads() != torch_threads:
        torch.set_num_threads(torch_threads)
    _layer_started = True


def set_numba_threads(n: int) -> None:
    """`numba.set_num_threads(n)` (per calling thread), skipped when already set (~1 us)."""
    me = threading.get_ident()
    if _numba_threads.get(me) != n:
        start_numba_threads()
        torch_threads = torch.get_num_threads()
        numba.set_num_threads(n)
        if torch.get_num_threads() != torch_threads:  # as starting the layer did
            torch.set_num_threads(torch_threads)
        _numba_threads[me] = n


class KernelChoice:
    """Which compiled variant runs a tick, by measured time: the results are the same for all
    (each env writes only its own entries), so the choice is a matter of speed only.

    Variants `(parallel, threads)`: the serial kernel; the parallel (`prange`) kernel on one
    thread, which numba compiles into a separate loop-body function (measured here 2x faster
    than the serial kernel for the training tick, the same for `World.step`); and, with more
    threads allowed, the parallel kernel on all of them, which pays off at large B on free cores
    and costs up to 20x when another process holds a core (a parallel tick waits for a thread
    the scheduler does not run). The parallel kernel on one thread runs first where it is a
    variant (for the training tick it measured 2-12x faster than the serial one here, and a
    first tick on the slower variant cost a short run a tenth of its kernel time), else the
    serial one; each other variant is tried for `PROBE` ticks (one if it takes over
    `CLEAR_LOSS` times the best's median), and the fastest (by median) runs on. A variant's
    next try comes `period` ticks later: the period doubles each time it loses, and is long
    enough to keep the tries near 1 % of the time (up to `MAX_PERIOD`). When the running
    variant gets 1.5x slower than its best (another process took a core), the variants that
    measured less than twice its new time are tried at once.
    """

    PROBE = 3
    CLEAR_LOSS = 4.0
    FIRST_PERIOD = 8
    MAX_PERIOD = 8192

    def __init__(self, *, one_thread_parallel: bool = True) -> None:
        start_numba_threads()  # before its owner loads the parallel kernels
        """`one_thread_parallel`: the parallel kernel on one thread is a variant (not for
        `World.step`, where it measured the same as the serial one)."""
        self.one_thread_parallel = one_thread_parallel
        # the variant that runs first: the one that usually wins (its rivals are tried later)
        self.first = (True, 1) if one_thread_parallel else (False, 1)
        self.variants: list[tuple[bool, int]] = [self.first]
        self.best = self.first
        self.best_times: list[float] = []  # the best variant's last seconds per tick
        self.best_ref = math.inf  # its lowest median of 5 ticks since it won
        self.period: dict[tuple[bool, int], int] = {}
        self.next_probe: dict[tuple[bool, int], int] = {}
        self.last: dict[tuple[bool, int], float] = {}  # each variant's last median
        self.probe: tuple[bool, int] | None = None  # the variant being tried
        self.probe_times: list[float] = []
        self.current = self.best
        self.timed = True  # `record` times the current variant (not when it is the only one)
        self.ticks = 0
        self._threads = 0

    def _set_variants(self, threads: int) -> None:
        self._threads = threads
        variants = [(False, 1)] + ([(True, 1)] if self.one_thread_parallel else [])
        self.variants = variants + ([(True, threads)] if threads > 1 else [])
        # first tries in turn, `first` before its rivals
        in_turn = [self.first] + [v for v in self.variants if v != self.first]
        for k, v in enumerate(in_turn):
            if v not in self.period:
                self.period[v] = self.FIRST_PERIOD
                self.next_probe[v] = self.ticks + self.FIRST_PERIOD * k
        if self.best not in self.variants:  # the thread count changed: the fastest measured
            known = [v for v in self.variants if v in self.last]
            best = min(known, key=self.last.__getitem__) if known else self.first
            self.best, self.best_times, self.best_ref = best, [], math.inf
        if self.probe not in self.variants:
            self.probe, self.probe_times = None, []

    def pick(self, num_envs: int) -> bool:
        """This tick's kernel, True: the parallel one (numba's thread count is set for it)."""
        threads = max_threads(num_envs)
        if not MEASURED_CHOICE:
            if threads > 1:
                set_numba_threads(threads)
            return threads > 1
        if threads != self._threads:
            self._set_variants(threads)
        self.timed = len(self.variants) > 1
        if not self.timed:  # nothing to choose: nothing to time
            self.current = self.variants[0]
            return False
        if self.probe is None:
            for v in self.variants:
                if v != self.best and self.ticks >= self.next_probe[v]:
                    self.probe = v
                    break
        self.current = self.best if self.probe is None else self.probe
        parallel, n = self.current
        if parallel:
            set_numba_threads(n)
        return parallel

    def record(self, seconds: float) -> None:
        """The seconds the picked kernel took."""
        if not MEASURED_CHOICE or not self.timed:
            return
        self.ticks += 1
        if self.current == self.best:
            self.best_times = [*self.best_times[-15:], seconds]
            if len(self.best_times) >= 5:
                now = _median(self.best_times[-5:])
                if now > 1.5 * self.best_ref:  # got slower: try the ones that may win now
                    for v in self.variants:
                        if v != self.best and self.last.get(v, 0.0) < 2 * now:
                            self.next_probe[v] = min(self.next_probe[v], self.ticks)
                    self.best_ref, self.best_times = now, self.best_times[-5:]
                self.best_ref = min(self.best_ref, now)
            return
        self.probe_times.append(seconds)
        # a variant that takes over `CLEAR_LOSS` times the best's median on its first tick has
        # lost (the serial training tick measured 6-10x the parallel one here: two more ticks
        # of it cost a short run ~1.2 ms)
        clear_loss = (
            len(self.probe_times) == 1
            and len(self.best_times) >= self.PROBE
            and seconds > self.CLEAR_LOSS * _median(self.best_times)
        )
        if len(self.probe_times) < self.PROBE and not clear_loss:
            return
        v, self.probe = self.probe, None
        other = self.last[v] = _median(self.probe_times)
        mine = _median(self.best_times) if self.best_times else math.inf
        if other < 0.95 * mine:
            winner, loser, ratio = v, self.best, mine / other
            self.last[self.best] = mine
            self.best, self.best_times, self.best_ref = v, self.probe_times, other
        else:
            winner, loser, ratio = self.best, v, other / max(mine, 1e-12)
        self.period[winner] = self.FIRST_PERIOD
        # the loser's next try: later each time it loses, and late enough to cost ~1 %
        cost = min(ratio, 1e3) * self.PROBE * 100
        self.period[loser] = int(min(max(2 * self.period[loser], cost), self.MAX_PERIOD))
        self.next_probe[loser] = self.ticks + self.period[loser]
        self.probe_times = []


class DirectCalls:
    """Calls of compiled kernels without numba's per-call dispatch (resolving the types of
    some 50 arguments: ~4 us of an 8 us B=1 kernel call): after a first call through the
    dispatcher, the compiled entry point for those argument types is called directly. The
    owner passes arguments of the same types on every call (its own arrays, the world's int64
    state, the table's dtype), so the entry point stays the right one; the dispatcher is kept
    where numba has none at hand."""

    def __init__(self) -> None:
        self._entry: dict[int, object] = {}

    def __call__(self, kernel, args: tuple):
        entry = self._entry.get(id(kernel))
        if entry is not None:
            return entry(*args)
        out = kernel(*args)
        overloads = getattr(kernel, "overloads", {})
        if len(overloads) == 1:
            # the dispatcher ran an exact match of these arguments' types (or compiled one):
            # the only one. numba.typeof of some 30 arguments, tuples among them, took 0.7-6 ms
            # here, in a short run's first ticks.
            (compiled,) = overloads.values()
        else:
            compiled = overloads.get(tuple(numba.typeof(a) for a in args))
        self._entry[id(kernel)] = getattr(compiled, "entry_point", None) or kernel
        return out


def _median(xs: list[float]) -> float:
    return sorted(xs)[len(xs) // 2]


COMPILING = (
    "loading the compiled kernels (the first run after an install or an update compiles them: "
    "about a minute on 2 cores; later runs load them from numba's cache)"
)


@contextmanager
def compile_notice(say: Callable[[str], None], after: float = 3.0) -> Iterator[None]:
    """Say `COMPILING` if the block still runs `after` seconds in, and afterwards how long it
    took: loading the kernels from numba's cache takes well under a second here, compiling them
    a minute, silently. (Compiling leaves the GIL free in LLVM's calls, so the timer's thread
    gets to speak.)"""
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
    "MEASURED_CHOICE",
    "PARALLEL_MIN_ENVS",
    "DirectCalls",
    "FusedUnavailable",
    "KernelChoice",
    "compile_notice",
    "int64_array_at",
    "jit",
    "max_threads",
    "numba",
    "set_numba_threads",
    "start_numba_threads",
    "prange",
    "serial_and_parallel",
]
