"""Dense Q-table: batched update, epsilon-greedy selection and the epsilon schedule (SPEC 7).

Memory layout. The table is one flat storage of `num_states * num_actions + 1` elements; `values`
is a `[num_states, num_actions]` view of the first part and the last element is a *trash* slot:
envs that must not learn are redirected there, so the update needs no data-dependent branches or
shapes. The update also keeps two scratch accumulators (sum of targets, count) of the same flat
size, allocated on the first `update` and always left all-zero between calls; so a learning table
takes 3x `table_bytes` (`footprint_bytes`), and `check_table_fits` checks that before allocating.
The two accumulators are the real and imaginary parts of one complex tensor, so one `index_add_`
of `target + 1j` sums targets and counts (complex addition adds the parts separately, in the
table's float dtype) and one gather reads both back.
"""

from __future__ import annotations

import mmap
import os
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

if TYPE_CHECKING:
    from hybridq.world.draws import MTState

GIB = 2**30
_SUPPORTED_DTYPES = (torch.float32, torch.float64)
_MEAN_ABS_CHUNK = 1 << 22  # elements per chunk in mean_abs_change: bounded temporary memory


class TableTooLarge(MemoryError):
    """The requested Q-table (plus update scratch) would exceed the memory limit."""


def _element_size(dtype: torch.dtype) -> int:
    if dtype not in _SUPPORTED_DTYPES:
        raise ValueError(f"Q-table dtype must be torch.float32 or torch.float64, got {dtype}")
    return torch.empty((), dtype=dtype).element_size()


def _check_sizes(num_states: int, num_actions: int) -> tuple[int, int]:
    for name, v in (("num_states", num_states), ("num_actions", num_actions)):
        if isinstance(v, bool) or int(v) != v or v < 1:
            raise ValueError(f"{name} must be a positive integer, got {v!r}")
    return int(num_states), int(num_actions)


def table_bytes(num_states: int, num_actions: int, dtype: torch.dtype = torch.float32) -> int:
    """Bytes of the Q-values storage alone (`num_states * num_actions` + the trash slot)."""
    n, a = _check_sizes(num_states, num_actions)
    return (n * a + 1) * _element_size(dtype)  # Python ints: exact for any size


def footprint_bytes(num_states: int, num_actions: int, dtype: torch.dtype = torch.float32) -> int:
    """Bytes a learning `QTable` allocates: the table plus its two update accumulators."""
    return 3 * table_bytes(num_states, num_actions, dtype)


def physical_memory_bytes() -> int:
    """The machine's physical memory, from `sysconf`."""
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def check_table_fits(
    num_states: int,
    num_actions: int,
    limit_bytes: int | None = None,
    dtype: torch.dtype = torch.float32,
) -> int:
    """Raise `TableTooLarge` unless a learning table fits in `limit_bytes`; return its footprint.

    The default limit is half the physical memory. Nothing is allocated here, so this is the
    check to run before building a `QTable` from a feature list.
    """
    need = footprint_bytes(num_states, num_actions, dtype)
    if limit_bytes is None:
        limit, what = physical_memory_bytes() // 2, "half the physical memory"
    else:
        limit, what = int(limit_bytes), "the configured limit"
    if need > limit:
        table = table_bytes(num_states, num_actions, dtype)
        raise TableTooLarge(
            f"Q-table of {int(num_states)} states x {int(num_actions)} actions needs "
            f"{need / GIB:.2f} GiB ({table / GIB:.2f} GiB table + {(need - table) / GIB:.2f} GiB "
            f"update scratch), over {what} of {limit / GIB:.2f} GiB; use fewer or smaller state "
            "features"
        )
    return need


def epsilon_at(
    n_done: int | float | torch.Tensor, eps_start: float, eps_end: float, episodes: int
) -> float | torch.Tensor:
    """`eps_start * (eps_end / eps_start) ** (min(n_done, episodes) / episodes)` (SPEC 7).

    `n_done` = episodes completed so far (across all envs); constant `eps_end` after `episodes`.
    This equals the report's per-episode decay `eps_start * decay ** n` with
    `decay = (eps_end / eps_start) ** (1 / episodes)`. A tensor `n_done` gives a float64 tensor.
    """
    if episodes <= 0:
        raise ValueError(f"episodes must be positive, got {episodes}")
    if not (0.0 <= eps_end <= 1.0 and 0.0 <= eps_start <= 1.0):
        raise ValueError(
            f"epsilons must be in [0, 1], got eps_start={eps_start}, eps_end={eps_end}"
        )
    if eps_start == 0.0:
        if eps_end != 0.0:
            raise ValueError("eps_start = 0 cannot decay geometrically to a positive eps_end")
        return torch.zeros_like(n_done, dtype=torch.float64) if torch.is_tensor(n_done) else 0.0
    ratio = eps_end / eps_start
    if isinstance(n_done, torch.Tensor):
        frac = n_done.to(torch.float64).clamp(0, episodes) / episodes
        return eps_start * torch.pow(ratio, frac)
    frac = min(max(n_done, 0), episodes) / episodes
    return eps_start * ratio**frac


def numpy_dtype(dtype: torch.dtype) -> np.dtype:
    """The numpy dtype of a torch dtype (a tensor's `.numpy()` view has it)."""
    return torch.empty(0, dtype=dtype).numpy().dtype


def lazy_zeros(n: int, dtype: torch.dtype) -> torch.Tensor:
    """An all-zero `[n]` tensor whose memory the OS maps only where it is written, in small
    pages. A large table written sparsely (corridor20's 150 MiB) then costs the 4 KiB pages it
    touches, not a memset of all of them (0.1-0.2 s per table here). An anonymous mapping, not
    numpy's zeros: numpy asks for transparent huge pages on large arrays, and a first write
    then zeroes 2 MiB; corridor20's first training loop in a process ran 0.5 s instead of 0.15
    in the kernel's page faults."""
    np_dtype = numpy_dtype(dtype)
    nbytes = n * np_dtype.itemsize
    if nbytes < _LAZY_MIN_BYTES:  # below numpy's huge-page size: calloc is as lazy
        return torch.from_numpy(np.zeros(n, dtype=np_dtype))
    buf = mmap.mmap(-1, nbytes)  # zero pages, mapped on first write; lives as long as the array
    if hasattr(buf, "madvise") and hasattr(mmap, "MADV_NOHUGEPAGE"):
        buf.madvise(mmap.MADV_NOHUGEPAGE)
    return torch.from_numpy(np.frombuffer(buf, dtype=np_dtype, count=n))


_LAZY_MIN_BYTES = 4 << 20


class QTable:
    """Dense `[num_states, num_actions]` Q-values, zero-initialised (SPEC 7).

    `limit_bytes` is passed to `check_table_fits`, which runs before anything is allocated.
    """

    def __init__(
        self,
        num_states: int,
        num_actions: int,
        dtype: torch.dtype = torch.float32,
        *,
        limit_bytes: int | None = None,
    ) -> None:
        n, a = _check_sizes(num_states, num_actions)
        check_table_fits(n, a, limit_bytes, dtype)
        self.num_states = n
        self.num_actions = a
        self.dtype = dtype
        self._trash = n * a  # flat index of the scratch slot masked-out envs write to
        self._storage = lazy_zeros(n * a + 1, dtype)
        self.values = self._storage[: n * a].view(n, a)
        self._acc: torch.Tensor | None = None  # complex: sums (real) and counts (imag)
        self._sum: torch.Tensor | None = None
        self._count: torch.Tensor | None = None

    @property
    def storage(self) -> torch.Tensor:
        """The flat `[S * A + 1]` storage behind `values` (row-major, then one trash slot that
        masked-out updates write to): what compiled kernels read and write in place."""
        return self._storage

    @property
    def nbytes(self) -> int:
        """Bytes of the values storage (trash slot included; update scratch not)."""
        return self._storage.numel() * self._storage.element_size()

    # -- action selection --------------------------------------------------------------------
    def greedy(self, states: torch.Tensor) -> torch.Tensor:
        """`argmax_a Q[s, a]` per env, int64 `[B]`; ties go to the lowest action index."""
        # argmax, not max(dim=1).indices: with 2 threads the latter took 7 ms per call here
        return self.values.index_select(0, states).argmax(dim=1)  # argmax: first maximum

    def epsilon_greedy(
        self, states: torch.Tensor, epsilon: float | torch.Tensor, rng: MTState
    ) -> torch.Tensor:
        """Epsilon-greedy actions, int64 `[B]`.

        Every call draws from `rng`, in this order and whatever `epsilon` is:
            u = rng.uniform(B)             (float32, torch.rand's numbers)
            r = rng.below(num_actions, B)  (torch.randint(0, num_actions)'s numbers)
        and returns `where(u < epsilon, r, greedy(states))`; so an independent reference replays
        the same actions from the same state. `epsilon` is a float or a tensor broadcastable to
        `[B]` (per-env epsilons). eps 0 gives greedy, eps 1 the `r` draw.
        """
        b = states.shape[0]
        # Fixed draw count per call: the stream never depends on epsilon or the data.
        u = rng.uniform(b)
        r = rng.below(self.num_actions, b)
        if not isinstance(epsilon, torch.Tensor) and epsilon >= 1.0:
            return r  # u < 1 always: the table is not read
        return torch.where(u < epsilon, r, self.greedy(states))

    # -- learning ----------------------------------------------------------------------------
    def scratch(self) -> torch.Tensor:
        """The update's accumulator, complex `[S * A + 1]`: per flat (s, a) the sum of the
        targets (real) and their count (imaginary), all zero between updates. `update` and the
        fused tick share it; allocated on first use."""
        if self._acc is None:
            ctype = torch.complex64 if self.dtype == torch.float32 else torch.complex128
            self._acc = lazy_zeros(self._storage.numel(), ctype)
            self._sum, self._count = self._acc.real, self._acc.imag
        return self._acc

    @torch.no_grad()
    def update(
        self,
        states: torch.Tensor,
        actions: torch.Tensor,
        rewards: torch.Tensor,
        next_states: torch.Tensor,
        terminated: torch.Tensor,
        learn_mask: torch.Tensor | None,
        alpha: float,
        gamma: float,
    ) -> None:
        """One batched Q-learning step over `B` envs (SPEC 7); returns nothing.

        target_i = r_i + gamma * max_a' Q[s'_i, a'] (bootstrap dropped where `terminated`), all
        read from the table BEFORE this call changes it. Envs sharing one `(s, a)` have their
        targets averaged and applied once: `Q[s,a] += alpha * (mean_target - Q[s,a])`. Envs with
        `learn_mask` False change nothing (None = all learn). All index tensors must hold valid
        indices, also for masked envs. Cost O(B), fixed shapes, deterministic.
        """
        flat = self._storage
        acc = self.scratch()
        # index_select / index_copy_ / index_fill_ rather than advanced indexing: same result,
        # less per-call overhead on the small [B] index tensors of every tick.
        boot = self.values.index_select(0, next_states).amax(dim=1)  # pre-update table
        boot.masked_fill_(terminated, 0.0)
        if gamma != 1.0:  # 1.0 * x == x exactly: skip the multiply
            boot.mul_(gamma)
        if rewards.dtype != self.dtype:
            rewards = rewards.to(self.dtype)
        target = boot.add_(rewards)  # = rewards + gamma * boot, in this dtype
        idx = torch.add(actions, states, alpha=self.num_actions)
        if learn_mask is not None:
            idx = torch.where(learn_mask, idx, self._trash)
        # Sums and counts per flat (s, a); CPU index_add_ on a 1-D tensor adds serially in index
        # order, so the sums (and hence results) are deterministic.
        acc.index_add_(0, idx, torch.complex(target, self._ones(target.shape[0])))
        pair = acc.index_select(0, idx)
        mean_target = torch.div(pair.real, pair.imag)
        old = flat.index_select(0, idx)
        # Written out (not lerp) so a plain reference of the formula reproduces it exactly:
        # new = old + alpha * (mean_target - old), each step rounded in this dtype.
        new = mean_target.sub_(old).mul_(alpha).add_(old)
        # Duplicate indices write identical values, so the order of the writes cannot matter.
        flat.index_copy_(0, idx, new)
        # Leave the accumulators all-zero again, touching only the entries used: O(B).
        acc.index_fill_(0, idx, 0)

    def _ones(self, n: int) -> torch.Tensor:
        ones = self.__dict__.get("_ones_cache")
        if ones is None or ones.shape[0] != n:
            ones = self._ones_cache = torch.ones(n, dtype=self.dtype)
        return ones

    # -- persistence and monitoring ----------------------------------------------------------
    def state_dict(self) -> dict[str, torch.Tensor]:
        """`{"values": values}`: a reference to the live table, not a copy (like `nn.Module`)."""
        return {"values": self.values}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Copy `state["values"]` into the table; its shape must match exactly."""
        v = state["values"]
        if tuple(v.shape) != tuple(self.values.shape):
            raise ValueError(
                f"Q-values of shape {tuple(v.shape)} do not fit a table of shape "
                f"{tuple(self.values.shape)}; the state features or action set differ"
            )
        self.values.copy_(v)

    def snapshot(self) -> torch.Tensor:
        """A copy of the values, for `mean_abs_change` at the next logging point."""
        return self.values.clone()

    def mean_abs_change(self, before: torch.Tensor) -> float:
        """Mean of |Q_now - before| over the whole table (SPEC 8's Q-convergence curve).

        Computed in float64 over fixed-size chunks, so no table-sized temporary is allocated.
        """
        if tuple(before.shape) != tuple(self.values.shape):
            raise ValueError(
                f"before has shape {tuple(before.shape)}, table {tuple(self.values.shape)}"
            )
        now = self._storage[: self._trash]
        prev = before.reshape(-1)
        total = 0.0
        for start in range(0, now.numel(), _MEAN_ABS_CHUNK):
            stop = start + _MEAN_ABS_CHUNK
            d = now[start:stop].to(torch.float64) - prev[start:stop].to(torch.float64)
            total += float(d.abs_().sum())
        return total / now.numel()


__all__ = [
    "GIB",
    "QTable",
    "TableTooLarge",
    "check_table_fits",
    "epsilon_at",
    "footprint_bytes",
    "physical_memory_bytes",
    "table_bytes",
]
