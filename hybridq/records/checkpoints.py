"""Resuming a training run and checkpointing it.

A checkpoint (`q_table.pt`, written by `run_files.save_checkpoint`) holds everything to continue
exactly: the Q-table, the loop's world state and RNG states (`TrainLoop.state_dict`), the
records' counters and Q-change state (`TrainProgress.state_dict`), the config and a fingerprint
of the maps. `Checkpointer` writes it; `Checkpointer.restore` checks a
loaded one against this run and continues from it. `resumed_config` and
`warn_edited_hydra_config` are what `resume=RUN_DIR` on the command line needs before that.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from hybridq.config.build import Components
from hybridq.config.schema import plain_config
from hybridq.learning.loop import LoopStateMismatch, NonFiniteQ, TrainLoop
from hybridq.learning.qlog import TableWatch
from hybridq.records.error_lines import one_line
from hybridq.records.run_files import (
    CheckpointWriter,
    check_checkpoint_fits,
    checkpoint_bytes,
    load_checkpoint,
    save_checkpoint,
    scenario_fingerprint,
)
from hybridq.records.run_folder import CHECKPOINT, CheckpointError
from hybridq.records.train_records import TrainProgress, TrainRecords

log = logging.getLogger(__name__)

# What a resumed run must share with its checkpoint to continue it exactly (the other keys, e.g.
# log_every, checkpoint_every, checkpoint_min_seconds, eval_episodes, progress_bar, num_threads,
# backend, may change on resume).
RUN_IDENTITY = ("env", "agent", "seed", "num_envs")


def _diff(a: Any, b: Any, prefix: str) -> list[str]:
    """Keys where two plain configs differ, as `key: a vs b`."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in list(a) + [k for k in b if k not in a]:
            out += _diff(a.get(k), b.get(k), f"{prefix}.{k}" if prefix else str(k))
        return out
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        return [
            d
            for k, (x, y) in enumerate(zip(a, b, strict=True))
            for d in _diff(x, y, f"{prefix}[{k}]")
        ]
    return [] if a == b else [f"{prefix}: {a!r} in the checkpoint, {b!r} here"]


def check_same_run(saved: dict, cfg: DictConfig, where: str | Path) -> None:
    """Raise `CheckpointError` if `cfg` differs from the checkpoint's config in `RUN_IDENTITY`."""
    now = plain_config(cfg)
    diffs = [d for key in RUN_IDENTITY for d in _diff(saved.get(key), now.get(key), key)]
    if diffs:
        more = f" (and {len(diffs) - 3} more)" if len(diffs) > 3 else ""
        raise CheckpointError(
            f"{where}: checkpoint is from another run config: {'; '.join(diffs[:3])}{more}; "
            f"`python -m hybridq.train resume={where}` alone continues the run as it was started"
        )


def warn_edited_hydra_config(run_dir: Path, saved: dict) -> None:
    """Warn if `run_dir/.hydra/config.yaml` no longer matches the checkpoint's config: a resume
    continues with the checkpoint's config, so edits to that file have no effect."""
    path = run_dir / ".hydra" / "config.yaml"
    try:
        recorded = OmegaConf.to_container(OmegaConf.load(path), resolve=True)
    except Exception:  # absent or unreadable: nothing to compare (the checkpoint decides)
        return
    if not isinstance(recorded, dict):
        return
    try:  # the run used num_envs clamped to agent.episodes (see train)
        recorded["num_envs"] = min(int(recorded["num_envs"]), int(recorded["agent"]["episodes"]))
    except (KeyError, TypeError, ValueError):
        pass
    diffs = [d for key in RUN_IDENTITY for d in _diff(saved.get(key), recorded.get(key), key)]
    if diffs:
        log.warning(
            "%s differs from the checkpoint's config (%s); the resumed run uses the checkpoint's "
            "config: edits to that file are ignored", path,
            "; ".join(d.replace(" here", " in the file") for d in diffs[:3]),
        )  # fmt: skip


def _override_key(override: str) -> str:
    key = override.split("=", 1)[0].lstrip("+~")
    return key.split("@", 1)[0]


def resumed_config(cfg: DictConfig, overrides: Sequence[str]) -> DictConfig:
    """The config of `resume=RUN_DIR` on the command line: the checkpoint's config, with the
    keys this command line overrides taken from `cfg` (so `resume=RUN_DIR` alone continues the
    run as it was started; an override of a `RUN_IDENTITY` key that disagrees with the
    checkpoint is then refused by `Checkpointer.restore`)."""
    saved = load_checkpoint(Path(cfg.resume))["config"]
    keys = [_override_key(o) for o in overrides]
    if any(k.split(".")[0] == "experiment" for k in keys):
        return cfg  # an experiment sets many keys: take the command line as composed
    try:
        merged = OmegaConf.merge(cfg, {k: v for k, v in saved.items() if k != "resume"})
        for key in keys:
            if key != "resume":
                OmegaConf.update(merged, key, OmegaConf.select(cfg, key), merge=False)
    except OmegaConfBaseException:
        return cfg  # an older or foreign config: let train() report what differs
    merged.resume = cfg.resume
    return merged


class CheckpointSpacing:
    """The training time between two periodic checkpoints: on the tick that completes a
    multiple of `checkpoint_every` episodes a checkpoint is due only if `min_seconds` of
    training have passed since the last one (or since the run started or resumed), so a short
    `checkpoint_every` on a fast map does not spend the run writing checkpoints. The final
    checkpoint and a stop's are always written."""

    def __init__(self, min_seconds: float, seconds: float) -> None:
        """`seconds`: the training clock now, at the start of the loop."""
        self.min_seconds, self.last = float(min_seconds), float(seconds)

    def due(self, seconds: float) -> bool:
        """Whether a checkpoint at `seconds` of training is due; if so, it counts as written."""
        if seconds - self.last < self.min_seconds:
            return False
        self.last = seconds
        return True


class Checkpointer:
    """The checkpoint of one training run in `run_dir/q_table.pt`: `restore` continues from a
    loaded one, `save` writes one of now on a background thread (`CheckpointWriter`: the loop
    goes on meanwhile, one write at a time), `wait` blocks until it is on disk."""

    def __init__(
        self,
        run_dir: Path,
        cfg: DictConfig,
        parts: Components,
        loop: TrainLoop,
        progress: TrainProgress,
    ) -> None:
        self.path = Path(run_dir) / CHECKPOINT
        self.cfg, self.parts, self.loop, self.progress = cfg, parts, loop, progress
        self.fingerprint = scenario_fingerprint(parts.scenarios)
        self.writer = CheckpointWriter()
        self._identity = {
            "encoder": parts.encoder.describe(),
            "config": plain_config(cfg),
            "fingerprint": self.fingerprint,
        }

    def restore(self, ckpt: dict, where: str | Path) -> None:
        """Continue from `ckpt` (loaded from `where`): the loop's state, the Q-table and the
        progress counters. Raises `CheckpointError` if it was made for another encoder, action
        set, map or `RUN_IDENTITY`, or is damaged."""
        parts, loop = self.parts, self.loop
        check_checkpoint_fits(ckpt, parts.encoder, self.fingerprint, parts.world.num_actions, where)
        check_same_run(ckpt["config"], self.cfg, where)
        try:
            loop.load_state_dict(ckpt)
        except LoopStateMismatch as exc:
            raise CheckpointError(
                f"{where}: checkpoint's world state does not fit this run ({one_line(exc)})"
            ) from None
        parts.table.values.copy_(ckpt["q_table"])
        try:
            writes = TableWatch.resumed(loop.writes, parts.table.values, ckpt)
        except (KeyError, TypeError, IndexError, ValueError, RuntimeError, AttributeError):
            raise CheckpointError(f"{where}: checkpoint's q_before_entries is damaged") from None
        self.progress.table_writes = writes
        self.progress.load_state_dict(ckpt)
        try:
            self.progress.best.load_state_dict(ckpt, parts.table.values)
        except (KeyError, TypeError, ValueError) as exc:
            raise CheckpointError(f"{where}: checkpoint's best_table is damaged ({exc})") from None
        log.info("resumed from %s at episode %d", self.cfg.resume, self.progress.episodes)

    def save(self, records: TrainRecords) -> None:
        """Write a checkpoint of now (after the previous write ends), `records` flushed first so
        the files on disk reach its episode. Raises `NonFiniteQ` rather than replace a good
        checkpoint with a table holding inf/NaN (the entries written since the last one are
        checked)."""
        q_table, finite = self.progress.table_writes.pack()
        if not finite:
            raise NonFiniteQ(f"the Q-table holds inf/NaN at episode {self.progress.episodes}")
        records.flush()
        payload = {
            "q_table": q_table,
            **self._identity,
            **self.progress.state_dict(),
            **self.loop.state_dict(copy=False),
        }
        # made into bytes here (the copy of the live tensors), written on the writer's thread
        data = checkpoint_bytes(payload)
        self.writer.save(self.path, data, save=save_checkpoint)  # looked up now: tests patch it

    def wait(self, *, raise_error: bool = True) -> None:
        """Block until the last checkpoint is on disk; raise its write error unless told not."""
        self.writer.wait(raise_error=raise_error)
