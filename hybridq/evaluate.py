"""Greedy evaluation (epsilon 0; the hybrid still follows its guidance) against optimal steps.

All episodes run at once, one env each. An episode that comes back to a world state it was in
(robot cell, heading, readings, previous readings, every mover's position and direction) under
the deterministic greedy policy repeats that loop until it times out: it is cut there (Brent's
cycle detection, a compare per tick) and its end is filled in from the loop, as running it to
`max_steps` would give: outcome timeout, `max_steps` steps, the loop's rewards added one by one in
float32, the route extended. `eval.json` counts them (`cut_episodes`, with `cut_rule`).

`python -m hybridq.evaluate RUN_DIR [--episodes N] [--seed S]` re-evaluates a saved run and
rewrites its `eval.json` (keeping the training fields).
"""

from __future__ import annotations

import argparse
import json
import shlex
import signal
import sys
from pathlib import Path

import numpy as np
import torch
from hydra.errors import HydraException
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from hybridq.config.build import build
from hybridq.config.schema import EVAL_SEED_OFFSET, ConfigError, check_seed, plain_config, validate
from hybridq.learning.agents import Agent, HybridAgent, RegionsAgent
from hybridq.learning.qtable import QTable, TableTooLarge
from hybridq.maps.scenario import MapError, advance_mover
from hybridq.planning import GoalUnreachable, optimal_steps, optimal_steps_batch
from hybridq.records.run_files import (
    EVAL_JSON,
    CheckpointError,
    check_checkpoint_fits,
    load_checkpoint,
    run_folder_of,
    scenario_fingerprint,
    write_error,
    write_json,
)
from hybridq.world.outcomes import COLLISION, OUTCOME_NAMES, SUCCESS, TIMEOUT

# EVAL_SEED_OFFSET (hybridq.config.schema): evaluation draws mover phases from its own stream
# eval.json fields that describe the run the checkpoint came from (kept from the old eval.json
# only when its labels match the checkpoint's: a checkpoint copied from another run gets its own)
RUN_LABELS = ("agent", "env", "seed")
TRAINING_FIELDS = ("train_seconds", "env_steps", "episodes")
# State features that depend on the world state only (not on time): with these, a state seen
# again under the greedy policy means a loop. A feature not listed here turns the cut off.
LOOP_SAFE_FEATURES = frozenset(
    ("position", "heading", "sensors", "prev_sensors", "goal_direction", "progress",
     "path_heading", "lane_ahead", "lane_here", "mover_ahead", "guide_move")
)  # fmt: skip
CUT_RULE = (
    "an episode back in a world state it was in (cell, heading, readings, previous readings, "
    "movers) under the deterministic greedy policy loops until max_steps: stopped there and "
    "completed from the loop (timeout, max_steps steps, the loop's rewards)"
)
CUT_RING = 4096  # longest loop that can be cut (ticks of rewards kept per env)


class LoopCut:
    """Brent's cycle detection on every env's world state, one compare per tick.

    Per env: the state saved at the last power of two (`saved`), the ticks since (`lam`) and
    the last `ring` rewards. A state equal to the saved one closes a loop of `lam` ticks.
    """

    def __init__(self, world, n: int) -> None:
        self.world = world
        self.ring = max(64, min(CUT_RING, (1 << 24) // max(n, 1)))
        self.rewards = np.zeros((n, self.ring), dtype=np.float32)
        self.saved = self._key()
        self.power = torch.ones(n, dtype=torch.int64)
        self.lam = torch.zeros(n, dtype=torch.int64)
        self.loops: dict[int, tuple[int, int, np.ndarray]] = {}  # env -> (tick, length, rewards)

    def _key(self) -> torch.Tensor:
        st = self.world.state
        return torch.cat(
            [
                st.cell[:, None], st.heading[:, None], st.sensors, st.prev_sensors,
                st.mover_along, st.mover_dir,
            ],
            dim=1,
        )  # fmt: skip

    def tick(self, t: int, reward: torch.Tensor, running: torch.Tensor) -> torch.Tensor:
        """After tick `t` (0-based) with its rewards; `running`: envs whose episode goes on.
        Returns the envs whose loop closed now (recorded in `loops`)."""
        self.rewards[:, t % self.ring] = reward.numpy()
        key = self._key()
        self.lam += 1
        closed = running & (key == self.saved).all(1) & (self.lam <= self.ring)
        move = running & ~closed & (self.lam == self.power)
        if bool(move.any()):
            self.saved[move] = key[move]
            self.power[move] *= 2
            self.lam[move] = 0
        for b in closed.nonzero().squeeze(1).tolist():
            lam = int(self.lam[b])
            ticks = [(t - lam + 1 + k) % self.ring for k in range(lam)]
            self.loops[b] = (t, lam, self.rewards[b, ticks].copy())
        return closed

    def fill_returns(self, returns: torch.Tensor, max_steps: torch.Tensor) -> None:
        """Add each cut episode's remaining rewards (ticks t+1 .. max_steps-1) in tick order, in
        float32, as the uncut loop would have."""
        if not self.loops:
            return
        envs = list(self.loops)
        ret = returns.numpy()
        acc = ret[envs].copy()
        left = np.array([int(max_steps[b]) - 1 - self.loops[b][0] for b in envs])
        lam = np.array([self.loops[b][1] for b in envs])
        cyc = np.zeros((len(envs), int(lam.max())), dtype=np.float32)
        for j, b in enumerate(envs):
            cyc[j, : lam[j]] = self.loops[b][2]
        rows = np.arange(len(envs))
        for u in range(int(left.max(initial=0))):  # one float32 addition per env and tick
            acc = np.where(u < left, acc + cyc[rows, u % lam], acc)
        ret[envs] = acc


_PARTS: dict[tuple, object] = {}  # the last evaluations' built parts (see _eval_parts)


def _eval_parts(cfg: DictConfig, n: int, seed: int, table: QTable):
    """`build(cfg, num_envs=n, seed=seed, table=table)`, reused for the same config, size,
    seed and table (training's periodic evaluations): the world's generator is seeded again,
    so the evaluation is the one a fresh build gives. Planning and baking cost 0.1-0.5 s a
    build; the last two are kept."""
    key = (json.dumps(plain_config(cfg), sort_keys=True, default=str), n, seed, id(table))
    parts = _PARTS.get(key)
    if parts is None or parts.table is not table:
        parts = build(cfg, num_envs=n, seed=seed, table=table)
        while len(_PARTS) >= 2:
            _PARTS.pop(next(iter(_PARTS)))
        _PARTS[key] = parts
    else:
        parts.world.generator.manual_seed(int(seed))
    return parts


def forget_eval_parts() -> None:
    """Drop the kept parts (and the tables they hold)."""
    _PARTS.clear()


def loop_cut_applies(agent) -> bool:
    """The greedy policy is a function of the world state: a known agent type (a subclass may
    keep its own state) and only time-free state features."""
    return type(agent) in (Agent, HybridAgent, RegionsAgent) and all(
        str(f) in LOOP_SAFE_FEATURES for f in agent.encoder.features
    )


def _extend_route(route: list[dict], t: int, lam: int, max_steps: int) -> None:
    """The route of an episode cut after tick `t` in a loop of `lam` ticks, as running it on to
    `max_steps` records it: the loop's snapshots again, then the final pose (a timeout)."""
    for k in range(t + 1, max_steps):
        route.append({**route[k - lam], "steps": k})
    last = route[max_steps - lam]
    final = {k: v for k, v in last.items() if k not in ("action", "guided", "on_path")}
    route.append({**final, "steps": max_steps, "end": TIMEOUT})


def evaluate(
    cfg: DictConfig,
    table: QTable,
    *,
    episodes: int | None = None,
    seed: int | None = None,
    record_env: int | None = None,
    cut_loops: bool = True,
) -> dict:
    """Run one greedy episode in each of `episodes` envs; returns the eval.json metrics.

    With `record_env`, the result also holds that env's route: per tick its cell, heading,
    sensors, movers and which branch chose the action (for plots and animations).
    `cut_loops`: stop the episodes that loop (see the module docstring; same results).
    """
    n = int(episodes or cfg.eval_episodes)
    seed = cfg.seed + EVAL_SEED_OFFSET if seed is None else seed
    parts = _eval_parts(cfg, n, seed, table)
    world, agent = parts.world, parts.agent
    obs = world.reset()
    along0, dir0 = world.state.mover_along.clone(), world.state.mover_dir.clone()
    generator = torch.Generator().manual_seed(seed)

    finished = torch.zeros(n, dtype=torch.bool)
    steps = torch.zeros(n, dtype=torch.int64)
    outcome = torch.zeros(n, dtype=torch.int64)
    returns = torch.zeros(n)
    hit = torch.zeros(n, dtype=torch.bool)  # any collision, also where collisions do not end it
    route: list[dict] = []
    cut = LoopCut(world, n) if cut_loops and loop_cut_applies(agent) else None
    cut_envs = torch.zeros(n, dtype=torch.bool)
    t = 0
    while not bool(finished.all()):
        states = agent.encode(obs)
        decision = agent.act(obs, states, 0.0, generator)
        if record_env is not None and not bool(finished[record_env]):
            snap = world.snapshot(record_env)
            snap["action"] = int(decision.actions[record_env])
            snap["guided"] = bool(decision.guided[record_env])
            snap["on_path"] = bool(
                world.on_path[world.frame_offset[record_env] + obs.cell[record_env]]
            )
            route.append(snap)
        res = world.step(decision.actions)
        r = parts.rewards(
            world.scenario_of_env, res.outcome, res.collided, decision.guided_reward,
            world.frame_offset + obs.cell, world.frame_offset + res.next_obs.cell,
        )  # fmt: skip
        returns += torch.where(finished, 0.0, r)
        hit |= res.collided & ~finished
        newly = res.done & ~finished
        steps = torch.where(newly, res.episode_steps, steps)
        outcome = torch.where(newly, res.outcome, outcome)
        finished |= res.done
        obs = res.obs
        if record_env is not None and bool(newly[record_env]):
            route.append(_final_pose(parts.scenarios, world, res, record_env, route[-1]))
        if cut is not None:
            closed = cut.tick(t, r, ~finished)
            if bool(closed.any()):
                steps = torch.where(closed, world.env_max_steps, steps)
                outcome = torch.where(closed, TIMEOUT, outcome)
                finished |= closed
                cut_envs |= closed
                if record_env is not None and bool(closed[record_env]):
                    _, lam, _ = cut.loops[record_env]
                    _extend_route(route, t, lam, int(world.env_max_steps[record_env]))
        t += 1
    if cut is not None:
        cut.fill_returns(returns, world.env_max_steps)

    optimal = np.full(n, -1, dtype=np.int64)
    for i, scen in enumerate(parts.scenarios):
        envs = (world.scenario_of_env == i).nonzero().squeeze(1)
        if scen.movers:
            m = len(scen.movers)
            optimal[envs.numpy()] = np.asarray(
                optimal_steps_batch(
                    scen,
                    along0[envs, :m].numpy(),
                    dir0[envs, :m].numpy(),
                    max_steps=int(world.max_steps[i]),
                )
            )
        else:
            best = optimal_steps(scen)
            optimal[envs.numpy()] = -1 if best is None else best
    success = (outcome == SUCCESS).numpy()
    collided = ((outcome == COLLISION) | hit).numpy()
    st = steps.numpy()
    # steps, optimal steps and their ratio over the same episodes: the successful ones
    ok = success & (optimal > 0)
    result = {
        "eval_episodes": n,
        "eval_seed": seed,
        "success_rate": float(success.mean()),
        # episodes with a collision: the ones it ended, or (collision_ends_episode false) any hit
        "collision_rate": float(collided.mean()),
        "timeout_rate": float((outcome == TIMEOUT).float().mean()),
        "mean_steps": float(st[ok].mean()) if ok.any() else None,
        "mean_return": float(returns.mean()),
        "optimal_steps": float(optimal[ok].mean()) if ok.any() else None,
        "optimal_steps_all": float(optimal[optimal > 0].mean()) if (optimal > 0).any() else None,
        "optimal_steps_per_episode": optimal.tolist(),
        "steps_per_episode": st.tolist(),
        "outcome_per_episode": [OUTCOME_NAMES[o] for o in outcome.tolist()],
        "optimality_ratio": float((st[ok] / optimal[ok]).mean()) if ok.any() else None,
        "cut_episodes": int(cut_envs.sum()),
        "cut_rule": CUT_RULE if cut is not None else "off",
    }
    if len(parts.scenarios) > 1:
        scen = world.scenario_of_env.numpy()
        result["per_scenario"] = [
            {
                "scenario": s.name,
                "episodes": int((scen == i).sum()),
                # None for a world no evaluation episode ran on (more worlds than episodes)
                "success_rate": float(success[scen == i].mean()) if (scen == i).any() else None,
                "collision_rate": float(collided[scen == i].mean()) if (scen == i).any() else None,
            }
            for i, s in enumerate(parts.scenarios)
        ]
    if record_env is not None:
        result["route"] = route
    return result


def _final_pose(scenarios, world, res, env: int, last: dict) -> dict:
    """The pose an episode ended in (before the auto-reset), with the outcome as `end`."""
    obs = res.next_obs
    r, c = world.row_col(obs.cell[env : env + 1])
    scen = scenarios[int(world.scenario_of_env[env])]
    movers, dirs = [], []
    for mv, (mr, mc), d in zip(scen.movers, last["movers"], last["mover_dir"], strict=True):
        along, d = advance_mover(mc if mv.axis == "h" else mr, int(d), mv.lo, mv.hi)
        movers.append(mv.cell(along))
        dirs.append(d)
    return {
        "cell": (int(r), int(c)),
        "heading": int(obs.heading[env]),
        "sensors": tuple(int(v) for v in obs.sensors[env]),
        "prev_sensors": tuple(int(v) for v in obs.prev_sensors[env]),
        "steps": int(res.episode_steps[env]),
        "movers": movers,
        "mover_dir": dirs,
        "end": int(res.outcome[env]),
    }


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{value} is not allowed; must be >= 1")
    return value


def _seed(text: str) -> int:
    try:
        value = int(text)
        check_seed("--seed", value)
    except ValueError as exc:  # ConfigError is a ValueError
        raise argparse.ArgumentTypeError(
            str(exc) if isinstance(exc, ConfigError) else f"{text!r} is not an integer"
        ) from None
    return value


def load_run(run_dir: Path) -> tuple[DictConfig, QTable]:
    """The config and Q-table of a run folder, checked against what the config builds now.

    Raises `CheckpointError` for a missing, corrupt or mismatched checkpoint (another encoder,
    action set or map than its config now gives), and the config/map errors of `build`.
    """
    ckpt = load_checkpoint(run_dir)
    try:
        cfg = OmegaConf.create(ckpt["config"])
        validate(cfg)
    except (ValueError, KeyError, TypeError, OmegaConfBaseException) as exc:
        raise CheckpointError(f"{run_dir}: checkpoint's config is unusable ({exc})") from None
    values = ckpt["q_table"]
    table = QTable(*values.shape)
    table.values.copy_(values)
    parts = build(cfg, num_envs=1, table=table)
    check_checkpoint_fits(
        ckpt,
        parts.encoder,
        scenario_fingerprint(parts.scenarios),
        parts.world.num_actions,
        run_dir,
    )
    if not bool(torch.isfinite(table.values).all()):
        raise CheckpointError(f"{run_dir}: checkpoint's Q-table holds inf or NaN values")
    return cfg, table


def _raise_interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt(signum)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m hybridq.evaluate",
        description="Greedy evaluation of a saved run; rewrites RUN_DIR/eval.json.",
    )
    parser.add_argument(
        "run_dir", type=Path, help="a run folder containing q_table.pt, or that file"
    )
    parser.add_argument(
        "--episodes", type=_positive_int, default=None, help="greedy episodes (default: config)"
    )
    parser.add_argument("--seed", type=_seed, default=None, help="mover-phase seed for evaluation")
    parser.add_argument(
        "env_overrides",
        nargs="*",
        metavar="ENV_OVERRIDE",
        help="other worlds to evaluate the run's table on, as Hydra env overrides (env=dynamic35, "
        "or env=movingai env.map=PATH env.scen=PATH 'env.scen_lines=[0]' 'env.movers=[...]'); "
        "the result goes to RUN_DIR/eval-NAME.json, never over eval.json. Needs a "
        "position-free state (no `position` feature).",
    )
    args = parser.parse_intermixed_args(argv)  # options may follow the overrides
    # SIGTERM (a scheduler) as Ctrl-C: one line, exit 143, eval.json left as it was
    previous = signal.signal(signal.SIGTERM, _raise_interrupt)
    try:
        return _evaluate_run(args)
    except KeyboardInterrupt as exc:
        signum = exc.args[0] if exc.args and isinstance(exc.args[0], int) else signal.SIGINT
        print(
            f"interrupted ({signal.Signals(signum).name}); eval.json was not rewritten",
            file=sys.stderr,
        )
        return 128 + signum
    finally:
        signal.signal(signal.SIGTERM, previous)


def on_other_worlds(cfg: DictConfig, env_overrides: list[str], where: Path) -> DictConfig:
    """The run's config with its env replaced by the one `env_overrides` compose (`env=NAME`
    first, then `env.KEY=VALUE`s; without `env=`, the run's own env config is the base).
    Refuses (`ConfigError`) overrides of other keys and a state that depends on the map."""
    from hybridq.config.schema import compose_config, plain_config

    bad = [o for o in env_overrides if not o.lstrip("+~").startswith("env")]
    if bad:
        raise ConfigError(f"{bad[0]}: only env overrides (env=..., env.KEY=...) choose the worlds")
    if "position" in [str(f) for f in cfg.agent.features]:
        raise ConfigError(
            f"{where}: the table's state has the `position` feature, whose values mean cells of "
            "the training map: it cannot be used on other worlds (a position-free agent can)"
        )
    base = (
        [] if any(o.split("=", 1)[0] == "env" for o in env_overrides) else [f"env={cfg.env.name}"]
    )
    env = compose_config([*base, *env_overrides]).env
    other = OmegaConf.create(plain_config(cfg))
    other.env = OmegaConf.to_container(env, resolve=True, enum_to_str=True)
    validate(other)
    return other


def _world_name(env: DictConfig) -> str:
    """`eval-NAME.json`'s NAME: the env's name, with the Moving AI map's for env=movingai."""
    name = str(env.name)
    if name == "movingai" and env.get("map"):
        name += "-" + Path(str(env.map)).stem
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)


def _evaluate_run(args: argparse.Namespace) -> int:
    try:
        run_dir = run_folder_of(args.run_dir)
        cfg, table = load_run(run_dir)
        if args.env_overrides:
            cfg = on_other_worlds(cfg, list(args.env_overrides), run_dir)
            check_same_encoding(cfg, table, run_dir)
        result = evaluate(cfg, table, episodes=args.episodes, seed=args.seed)
    except (CheckpointError, MapError, ConfigError, GoalUnreachable, TableTooLarge) as exc:
        print(f"error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    except (HydraException, OmegaConfBaseException) as exc:
        print(f"error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    if args.env_overrides:
        return _write_other_worlds(run_dir, cfg, result)
    path = run_dir / EVAL_JSON
    try:
        previous = json.loads(path.read_text()) if path.exists() else {}
    except (OSError, ValueError):
        previous = {}  # unreadable: rewritten whole below
    if not isinstance(previous, dict):
        previous = {}
    labels = {"agent": cfg.agent.name, "env": cfg.env.name, "seed": int(cfg.seed)}
    if any(k in previous and previous[k] != v for k, v in labels.items()):
        # the old eval.json is of another run (the checkpoint was copied in): drop its fields
        previous = {k: v for k, v in previous.items() if k not in TRAINING_FIELDS}
    keep = {k: v for k, v in previous.items() if k not in result}  # the training fields
    try:
        write_json(path, {**keep, **result, **labels})
    except OSError as exc:
        err = write_error(exc, run_dir)
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(
        f"success {result['success_rate']:.1%}  collision {result['collision_rate']:.1%}  "
        f"timeout {result['timeout_rate']:.1%}  mean steps {result['mean_steps']}  "
        f"optimal {result['optimal_steps']}  ratio {result['optimality_ratio']}"
    )
    print(f"wrote {shlex.quote(str(path))}")
    return 0


def check_same_encoding(cfg: DictConfig, table: QTable, where: Path) -> None:
    """Refuse a table whose state encoding the other worlds would read differently."""
    parts = build(cfg, num_envs=1, table=table)
    if parts.encoder.num_states != table.num_states:
        raise CheckpointError(
            f"{where}: the table has {table.num_states} states, these worlds' encoding "
            f"{parts.encoder.num_states} ({parts.encoder.describe()})"
        )


def _write_other_worlds(run_dir: Path, cfg: DictConfig, result: dict) -> int:
    path = run_dir / f"eval-{_world_name(cfg.env)}.json"
    record = {
        **result,
        "agent": str(cfg.agent.name),
        "env": str(cfg.env.name),
        "trained_on": json.loads((run_dir / EVAL_JSON).read_text()).get("env")
        if (run_dir / EVAL_JSON).is_file()
        else None,
        "env_config": OmegaConf.to_container(cfg.env, resolve=True, enum_to_str=True),
    }
    try:
        write_json(path, record)
    except OSError as exc:
        print(f"error: {write_error(exc, run_dir)}", file=sys.stderr)
        return 2
    _print_summary(result)
    print(f"wrote {shlex.quote(str(path))}")
    return 0


def _print_summary(result: dict) -> None:
    print(
        f"success {result['success_rate']:.1%}  collision {result['collision_rate']:.1%}  "
        f"timeout {result['timeout_rate']:.1%}  mean steps {result['mean_steps']}  "
        f"optimal {result['optimal_steps']}  ratio {result['optimality_ratio']}"
    )


if __name__ == "__main__":
    sys.exit(main())
