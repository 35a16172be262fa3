"""The training loop as library code: one tick over all envs (act, step, reward, Q update,
finite check, bookkeeping), on the torch backend or as one compiled loop (`FusedTick`).

`hybridq.train` runs it with its records and checkpoints around it; `hybridq.soak` and
`hybridq.bench` run it bare. A `TrainLoop` holds everything a checkpoint must capture to continue
exactly (`state_dict`).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
import torch
from omegaconf import DictConfig

from hybridq.learning.fused_tick import FusedTick, FusedUnavailable
from hybridq.learning.qlog import WriteLog
from hybridq.world.choices import DEFAULT_BACKEND
from hybridq.world.draws import MTState
from hybridq.world.state import STATE_FIELDS, Observation

if TYPE_CHECKING:
    from hybridq.config.build import Components

log = logging.getLogger(__name__)

# Entries up to which a table is compared whole at each logging point rather than through the
# log of its writes (35k entries: ~30 us a compare; the log's upkeep took ~100 us a point).
SMALL_TABLE = 1 << 16


class NonFiniteQ(FloatingPointError):
    """A Q-value became inf or NaN; the message names the state, action, tick and episode."""


class LoopStateMismatch(ValueError):
    """A saved loop state (`TrainLoop.state_dict`) that does not fit this loop: another number
    of envs, or damaged."""


@dataclass(slots=True)
class Finished:
    """The episodes that ended on one tick, in env order: their returns (float64), steps,
    outcomes and envs (int64), as numpy arrays valid until the next tick (the fused tick's are
    views of its buffers; the records copy them)."""

    returns: np.ndarray
    steps: np.ndarray
    outcomes: np.ndarray
    envs: np.ndarray


class EpisodeSink(Protocol):
    """Where `TrainLoop.tick_into` writes the ended episodes (the records' `EpisodeBuffer`):
    `arrays` (returns float64, steps, outcomes, envs int64), filled up to `n`."""

    n: int
    arrays: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]

    def put(self, finished: Finished) -> None:
        """Write `finished` at `n` (not counted: the caller moves `n` on)."""


class TrainLoop:
    """One training tick over all envs: act, step, reward, update, finite check, bookkeeping.

    Holds everything a checkpoint must capture to continue exactly: the world state and RNG,
    the agent RNG, the running episode returns and the counters (`state_dict`).
    """

    def __init__(self, cfg: DictConfig, parts: Components, *, track_writes: bool = False) -> None:
        """`track_writes`: log the table entries each tick writes (`writes`, a `WriteLog`), for
        the Q-change curve and the checkpoints of `train`; not for a table of at most
        `SMALL_TABLE` entries."""
        self.parts = parts
        self.world, self.agent, self.table = parts.world, parts.agent, parts.table
        self.alpha, self.gamma = float(cfg.agent.alpha), float(cfg.agent.gamma)
        # the agent's epsilon-greedy draws (the fused kernel draws from it in place)
        self.rng = MTState(int(cfg.seed))
        self.obs = self.world.reset()
        self.states = self.agent.encode(self.obs)
        self.episode_return = torch.zeros(self.world.num_envs)
        self.fused: FusedTick | None = None
        if cfg.get("backend", DEFAULT_BACKEND) == "fused":
            try:
                self.fused = FusedTick(
                    self.world, self.agent, self.table, parts.rewards, self.alpha, self.gamma
                )
            except FusedUnavailable as exc:  # e.g. a subclassed agent: its own act() must run
                log.warning("backend=fused: %s; using the torch tick (same results)", exc)
            self._next_states = torch.empty_like(self.states)
        self.ticks = 0
        self.env_steps = 0
        self.episodes_ended = 0  # all episodes that ended (train() may count fewer at the end)
        self.writes: WriteLog | None = None
        numel = self.table.values.numel()
        # A small table is compared whole (`writes` None), in less time than the log's upkeep.
        if track_writes and numel > SMALL_TABLE:
            self.writes = WriteLog(self.world.num_envs, self.table.dtype)

    @property
    def obs(self) -> Observation:
        """The world's observation of now. The fused tick does not need it (its kernel encodes
        the next states itself), so after a fused tick it is built only when something asks for
        it."""
        if self._obs is None:
            self._obs = self.world.observation()
        return self._obs

    @obs.setter
    def obs(self, value: Observation) -> None:
        self._obs = value

    def tick(self, epsilon: float) -> Finished | None:
        """One tick of every env; the episodes that ended on it (None if none)."""
        if self.fused is not None:
            n = self._fused_tick(epsilon, None, 0)
            return Finished(*self.fused.finished(n)) if n else None
        return self._torch_tick(epsilon)

    def tick_into(self, epsilon: float, sink: EpisodeSink) -> int:
        """`tick`, the episodes that ended on it written into `sink` from `sink.n` on (which
        stays: the caller counts what it takes); how many ended. The fused kernel writes them
        there itself, without per-tick arrays and copies."""
        at = sink.n
        if at + self.world.num_envs > len(sink.arrays[0]):
            raise ValueError(f"no room for {self.world.num_envs} episodes after {at}")
        if self.fused is not None:
            return self._fused_tick(epsilon, sink.arrays, at)
        finished = self._torch_tick(epsilon)
        if finished is None:
            return 0
        sink.put(finished)
        return len(finished.returns)

    def _torch_tick(self, epsilon: float) -> Finished | None:
        world, agent, table = self.world, self.agent, self.table
        decision = agent.act(self.obs, self.states, epsilon, self.rng)
        res = world.step(decision.actions)
        reward = self.parts.rewards(
            world.scenario_of_env, res.outcome, res.collided, decision.guided_reward,
            world.frame_offset + self.obs.cell, world.frame_offset + res.next_obs.cell,
        )  # fmt: skip
        next_states = agent.encode(res.next_obs)
        if self.writes is not None:  # the entries this update writes, and their values before
            index, before = self.writes.slot()
            written = torch.add(decision.actions, self.states, alpha=table.num_actions)
            written.masked_fill_(~decision.learn, -1)
            index[:] = written.numpy()
            before[:] = table.values.reshape(-1)[written.clamp(min=0)].numpy()
        table.update(
            self.states, decision.actions, reward, next_states, res.terminated, decision.learn,
            self.alpha, self.gamma,
        )  # fmt: skip
        # Finite check of the table rows of this tick's states (they hold the entries it wrote):
        # one gather, one sum, one sync, ~5 us on 256 envs against a ~500 us tick (dynamic35).
        rows = table.values.index_select(0, self.states)
        if not math.isfinite(float(rows.sum())):
            self._non_finite(rows, decision.actions, reward, res.episode_steps)
        self.episode_return += reward
        self.env_steps += world.num_envs
        self.ticks += 1
        self.obs = res.obs
        done = res.done
        if not bool(done.any()):
            self.states = next_states
            return None
        self.states = agent.encode(self.obs)
        ended = done.nonzero().squeeze(1)
        finished = Finished(
            self.episode_return[ended].numpy().astype(np.float64),
            res.episode_steps[ended].numpy().astype(np.int64),
            res.outcome[ended].numpy().astype(np.int64),
            ended.numpy(),
        )
        self.episode_return.masked_fill_(done, 0.0)
        self.episodes_ended += len(finished.returns)
        return finished

    def _fused_tick(self, epsilon: float, episodes: tuple | None, at: int) -> int:
        """`tick` as one compiled loop (`FusedTick`): the same draws, updates and records; the
        ended episodes into `episodes` from `at` (None: the kernel's own); how many ended."""
        fused, B = self.fused, self.world.num_envs
        if self.writes is not None:  # the kernel writes the tick's entries into the log
            fused.update_index, fused.update_before = self.writes.slot()
        n_done, bad = fused.tick(
            epsilon, self.rng, self.states, self._next_states, self.episode_return,
            episodes, at,
        )  # fmt: skip
        if bad >= 0:
            rows = self.table.values.index_select(0, self.states)
            self._non_finite(rows, fused.actions, fused.reward, fused.episode_steps)
        self.env_steps += B
        self.ticks += 1
        self.states, self._next_states = self._next_states, self.states
        self._obs = None  # the kernel encoded the next states itself; `obs` builds it if asked
        self.episodes_ended += n_done
        return n_done

    def _non_finite(self, rows, actions, reward, episode_steps) -> None:
        """Raise `NonFiniteQ` naming the first env whose state's Q-values went inf/NaN."""
        where = f"on training tick {self.ticks + 1}"
        bad = ~torch.isfinite(rows)
        if not bool(bad.any()):  # all finite, but their float32 sum overflowed: diverging
            raise NonFiniteQ(
                f"Q-values of magnitude {float(rows.abs().max()):g} {where} "
                f"({self.episodes_ended} episodes completed): the table diverges; check "
                "agent.alpha, agent.gamma and the reward scheme"
            )
        env = int(bad.any(1).nonzero()[0, 0])
        state, action = int(self.states[env]), int(actions[env])
        if not bool(bad[env, action]):  # another action of that state (not written now)
            action = int(bad[env].nonzero()[0, 0])
        described = ", ".join(f"{k}={v}" for k, v in self.parts.encoder.decode(state).items())
        names = self.world.action_names
        action_name = names[action] if action < len(names) else "?"
        raise NonFiniteQ(
            f"Q-value became {float(rows[env, action])} at state {state} ({described}), action "
            f"{action} ({action_name}) {where} (env {env}, step {int(episode_steps[env])} of "
            f"its episode, {self.episodes_ended} episodes completed; reward "
            f"{float(reward[env]):g}); check agent.alpha, agent.gamma and the reward scheme"
        )

    def state_dict(self, copy: bool = True) -> dict[str, Any]:
        """The world state and RNG, the agent RNG, the running returns and the counters.
        `copy` False: the world state and returns are the live tensors (the next tick changes
        them), for a caller that copies them at once."""
        state = self.world.state.clone() if copy else self.world.state
        return {
            "world_state": {name: getattr(state, name) for name in STATE_FIELDS},
            "world_rng": self.world.rng_state(),
            "agent_rng": self.rng.state_dict(),
            "episode_return": self.episode_return.clone() if copy else self.episode_return,
            "env_steps": self.env_steps,
            "ticks": self.ticks,
        }

    def load_state_dict(self, ckpt: dict[str, Any]) -> None:
        """Continue from `ckpt` (a checkpoint holding a `state_dict` and `episodes_done`); raises
        `LoopStateMismatch` if its world state does not fit this loop."""
        try:
            state = type(self.world.state)(**ckpt["world_state"])
            ret = ckpt["episode_return"]
            want = (self.world.num_envs,)
            if tuple(state.cell.shape) != want or tuple(ret.shape) != want:
                raise ValueError(f"{tuple(state.cell.shape)} envs, this config has {want}")
            world_rng, agent_rng = MTState(), MTState()  # both checked before either is set
            world_rng.load_state_dict(ckpt["world_rng"])
            agent_rng.load_state_dict(ckpt["agent_rng"])
        except (KeyError, TypeError, ValueError, RuntimeError, AttributeError) as exc:
            raise LoopStateMismatch(str(exc)) from None
        self.world.load_rng_state(world_rng.state_dict())
        self.rng.load_state_dict(agent_rng.state_dict())
        self.world.state = state
        self.episode_return = ret.clone()
        self.env_steps = int(ckpt["env_steps"])
        self.ticks = int(ckpt.get("ticks", self.env_steps // self.world.num_envs))
        self.episodes_ended = int(ckpt["episodes_done"])
        self.obs = self.world.observation()
        self.states = self.agent.encode(self.obs)
