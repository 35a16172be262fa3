"""Which table a run keeps, and when its training has settled (`keep_best`, `settle_evals`).

The greedy policy of a position-free table swings as it trains: on the crowd cases the periodic
evaluations of one run went 0.94, 0.94, then 0.24 (README, Crowds). `BestTable` follows the
periodic evaluations (`train.py`): it holds a copy of the table of the best one so far (most
successes, then fewest collisions, then fewest mean steps; an equal one later does not replace
it) and counts the evaluations since. The run keeps that table (`keep_best`), and stops once
the best was perfect and `settle_evals` evaluations in a row have not beaten it (`settled`).
Its state goes into the checkpoint, so a resumed run keeps and stops as the run it continues.
"""

from __future__ import annotations

import math

import torch

from hybridq.learning.qlog import pack_table


def eval_score(result: dict) -> tuple[float, float, float]:
    """The order of evaluations: success rate, then fewer collisions, then fewer mean steps."""
    steps = result.get("mean_steps")
    return (
        float(result["success_rate"]),
        -float(result["collision_rate"]),
        -math.inf if steps is None else -float(steps),
    )


class BestTable:
    """The best periodic evaluation so far: its score, the episodes done at it, a copy of the
    table then (`values`, None before the first), and the evaluations since it (`since`)."""

    def __init__(self) -> None:
        self.score: tuple[float, float, float] | None = None
        self.episode = 0
        self.values: torch.Tensor | None = None
        self.since = 0
        self._packed: torch.Tensor | dict | None = None  # `values` packed, once per copy

    def offer(self, result: dict, table: torch.Tensor, episodes: int) -> bool:
        """A periodic evaluation `result` of `table` after `episodes` episodes; True if it is
        the best so far (and the copy is taken)."""
        score = eval_score(result)
        if self.score is not None and score <= self.score:
            self.since += 1
            return False
        self.score, self.episode, self.since = score, int(episodes), 0
        if self.values is None:
            self.values = table.detach().clone()
        else:
            self.values.copy_(table)
        self._packed = None
        return True

    def settled(self, evals: int) -> bool:
        """The best evaluation was perfect (every episode a success) and `evals` evaluations in
        a row since have not beaten it (0: never settled). A run below that goes on: a table
        that has found nothing yet (plain q's first 50000 episodes on static35) may still."""
        return evals > 0 and self.score is not None and self.score[0] == 1.0 and self.since >= evals

    def state_dict(self) -> dict:
        """For a checkpoint (the table packed as the checkpoint's own, `qlog.pack_table`)."""
        if self.values is None:
            return {"best_table": None}
        if self._packed is None:
            self._packed = pack_table(self.values)
        return {
            "best_table": {
                "score": list(self.score),
                "episode": self.episode,
                "since": self.since,
                "values": self._packed,
            }
        }

    def load_state_dict(self, state: dict, like: torch.Tensor) -> None:
        """From a checkpoint's `state_dict`, its table made whole (`run_files.load_checkpoint`);
        `like`: the run's table. `ValueError` if the saved one does not fit it."""
        saved = state.get("best_table")
        if saved is None:
            self.__init__()
            return
        values = saved["values"]
        if not isinstance(values, torch.Tensor) or values.shape != like.shape:
            raise ValueError("the kept table does not fit the run's table")
        self.score = tuple(float(v) for v in saved["score"])
        self.episode, self.since = int(saved["episode"]), int(saved["since"])
        self.values = values.to(like.dtype).clone()
        self._packed = None
