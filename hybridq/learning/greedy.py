"""Greedy evaluation (epsilon 0; the hybrid still follows its guidance) against optimal steps.

`run_greedy` plays one greedy episode in every env of a world at once, with a given agent (its
Q-table inside) and reward scheme, and returns the metrics of `eval.json`; building those parts
from a run's config is the `hybridq.evaluate` command's job.

An episode that comes back to a world state it was in (robot cell, heading, readings, previous
readings, every mover's position and direction) under the deterministic greedy policy repeats
that loop until it times out: it is cut there (Brent's cycle detection, a compare per tick,
`LoopCut`) and its end is filled in from the loop, as running it to `max_steps` would give:
outcome timeout, `max_steps` steps, the loop's rewards added one by one in float32, the route
extended. The result counts them (`cut_episodes`, with `cut_rule`).

With `record_env`, the result's `route` is that env's episode as the world played it (the
pictures draw it; nothing re-simulates it). One entry per tick, the state the tick starts from
(`World.snapshot`: `steps`, `cell`, `heading`, the world's `sensors` and `prev_sensors`, `movers`
cells and `mover_dir`) and what the policy did (`action`, `guided`, `on_path`, `branch`: one of
`BRANCHES`); then one end entry: the pose the episode ended in before the world's auto-reset
(the world's `next_obs`: cell, heading, readings; the movers there, `next_movers`), its
`steps`, `end` (the outcome code) and, for a collision, `collision_at`, the cell the last move
went for.
"""

from __future__ import annotations

import numpy as np
import torch

from hybridq.learning import fused_greedy as fg
from hybridq.learning.agents import Agent, HybridAgent, RegionsAgent
from hybridq.learning.rewards import Rewards
from hybridq.maps.scenario import Scenario
from hybridq.planning.baselines import (
    hindsight_optimal_steps,
    optimal_steps,
    optimal_steps_batch,
)
from hybridq.world.batched import World
from hybridq.world.draws import MTState
from hybridq.world.kernels import FusedUnavailable
from hybridq.world.movers import mover_trajectories
from hybridq.world.outcomes import COLLISION, OUTCOME_NAMES, SUCCESS, TIMEOUT
from hybridq.world.state import StepResult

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
# Which branch of the policy chose a tick's action (a route entry's `branch`)
BRANCHES = ("astar", "free_space", "region", "q_table")


class LoopCut:
    """Brent's cycle detection on every env's world state, one compare per tick.

    Per env: the state saved at the last power of two (`saved`), the ticks since (`lam`) and
    the last `ring` rewards. A state equal to the saved one closes a loop of `lam` ticks.
    """

    def __init__(self, world: World, n: int) -> None:
        self.world = world
        self.ring = self.ring_size(n)
        self.rewards = np.zeros((n, self.ring), dtype=np.float32)
        self.saved = self._key()
        self.power = torch.ones(n, dtype=torch.int64)
        self.lam = torch.zeros(n, dtype=torch.int64)
        self.loops: dict[int, tuple[int, int, np.ndarray]] = {}  # env -> (tick, length, rewards)

    @staticmethod
    def ring_size(n: int) -> int:
        """Ticks of rewards kept per env (the longest loop cut) for `n` envs: up to 16M."""
        return max(64, min(CUT_RING, (1 << 24) // max(n, 1)))

    def _key(self) -> torch.Tensor:
        st = self.world.state
        return torch.cat(
            [
                st.cell[:, None], st.heading[:, None], st.sensors, st.prev_sensors,
                st.mover_at, st.mover_dir, st.mover_wait,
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


def loop_cut_applies(agent: Agent) -> bool:
    """The greedy policy is a function of the world state: a known agent type (a subclass may
    keep its own state) and only time-free state features."""
    return type(agent) in (Agent, HybridAgent, RegionsAgent) and all(
        str(f) in LOOP_SAFE_FEATURES for f in agent.encoder.features
    )


def branch_of(agent_name: str, guided: bool, on_path: bool) -> str:
    """Which branch chose a tick's action (one of `BRANCHES`): the Q-table unless guided; a
    guided tick is the regions agent's region action, else the A* guidance on the path or the
    free-space rule off it."""
    if not guided:
        return "q_table"
    if agent_name == RegionsAgent.name:
        return "region"
    return "astar" if on_path else "free_space"


class RouteRecorder:
    """The route of one env's first episode (the module docstring gives the entries)."""

    def __init__(self, world: World, scenarios: list[Scenario], agent_name: str, env: int):
        self.world, self.scenarios, self.agent_name, self.env = world, scenarios, agent_name, env
        self.route: list[dict] = []
        self._target = torch.zeros(1, dtype=torch.int64)  # frame cell the last tick's move went for

    def tick(self, cell: torch.Tensor, actions: torch.Tensor, guided: torch.Tensor) -> None:
        """Before the step: the state the tick starts from and the policy's choice."""
        world, b = self.world, self.env
        entry = world.snapshot(b)
        entry["action"] = int(actions[b])
        entry["guided"] = bool(guided[b])
        entry["on_path"] = bool(world.on_path[world.frame_offset[b] + cell[b]])
        entry["branch"] = branch_of(self.agent_name, entry["guided"], entry["on_path"])
        self.route.append(entry)
        # the cell the move goes for (the world's move table): where a collision happened
        ha = entry["heading"] * world.num_actions + entry["action"]
        self._target = cell[b : b + 1] + world.move_offset[ha]

    def end(self, res: StepResult) -> None:
        """After the step that ended the episode: its last pose and movers, before the
        auto-reset."""
        b, obs = self.env, res.next_obs
        at, dirs, _ = (t[b].tolist() for t in res.next_movers)
        self._end(
            obs.cell[b : b + 1], int(obs.heading[b]), tuple(int(v) for v in obs.sensors[b]),
            tuple(int(v) for v in obs.prev_sensors[b]), int(res.episode_steps[b]),
            int(res.outcome[b]), at, dirs,
        )  # fmt: skip

    def _end(self, cell: torch.Tensor, heading: int, sensors: tuple, prev_sensors: tuple,
             steps: int, outcome: int, at: list[int], dirs: list[int]) -> None:  # fmt: skip
        world, b = self.world, self.env
        r, c = world.row_col(cell)
        scen = self.scenarios[int(world.scenario_of_env[b])]
        m = len(scen.movers)
        entry = {
            "cell": (int(r), int(c)),
            "heading": heading,
            "sensors": sensors,
            "prev_sensors": prev_sensors,
            "steps": steps,
            "movers": [mv.cells[a] for mv, a in zip(scen.movers, at[:m], strict=True)],
            "mover_dir": [int(d) for d in dirs[:m]],
            "end": outcome,
        }
        if entry["end"] == COLLISION:  # the robot stayed where it was
            hr, hc = world.row_col(self._target)
            entry["collision_at"] = (int(hr), int(hc))
        self.route.append(entry)

    @classmethod
    def from_trace(
        cls, world: World, scenarios: list[Scenario], agent_name: str, env: int,
        played: fg.GreedyEpisodes,
    ) -> list[dict]:  # fmt: skip
        """The route of env `env` from the compiled evaluation's trace of it: the entries
        `tick`, `end` and `loop_to` make when the episode is played tick by tick."""
        rec = cls(world, scenarios, agent_name, env)
        rows = played.trace[: played.traced_ticks(env)]
        n, M = len(rows), world.num_movers
        movers = scenarios[int(world.scenario_of_env[env])].movers
        m = len(movers)
        cells = torch.from_numpy(rows[:, fg.T_CELL].copy())
        r, c = world.row_col(cells)
        on_path = world.on_path[world.frame_offset[env] + cells].tolist()
        ints = rows.tolist()
        r, c = r.tolist(), c.tolist()
        for k in range(n):
            row = ints[k]
            guided = bool(row[fg.T_GUIDED])
            rec.route.append({  # World.snapshot's entries, then the policy's choice
                "cell": (r[k], c[k]),
                "heading": row[fg.T_HEADING],
                "sensors": tuple(row[fg.T_SENSORS : fg.T_SENSORS + 3]),
                "prev_sensors": tuple(row[fg.T_PREV : fg.T_PREV + 3]),
                "steps": row[fg.T_STEPS],
                "movers": [mv.cells[a] for mv, a in zip(movers, row[fg.T_MOVERS :], strict=False)],
                "mover_dir": row[fg.T_MOVERS + M : fg.T_MOVERS + M + m],
                "action": row[fg.T_ACTION],
                "guided": guided,
                "on_path": bool(on_path[k]),
                "branch": branch_of(agent_name, guided, bool(on_path[k])),
            })  # fmt: skip
        last = ints[n - 1]
        ha = last[fg.T_HEADING] * world.num_actions + last[fg.T_ACTION]
        rec._target = cells[n - 1 : n] + world.move_offset[ha]
        t, lam = (int(v) for v in played.loop[env])
        if t >= 0:
            rec.loop_to(t, lam, int(world.env_max_steps[env]))
        else:
            e = played.end.tolist()
            sensors, prev = e[fg.E_SENSORS : fg.E_SENSORS + 3], e[fg.E_PREV : fg.E_PREV + 3]
            at, dirs = e[fg.E_MOVERS : fg.E_MOVERS + M], e[fg.E_MOVERS + M : fg.E_MOVERS + 2 * M]
            rec._end(
                torch.tensor([e[fg.E_CELL]]), e[fg.E_HEADING], tuple(sensors), tuple(prev),
                e[fg.E_STEPS], e[fg.E_OUTCOME], at, dirs,
            )  # fmt: skip
        return rec.route

    def loop_to(self, t: int, lam: int, max_steps: int) -> None:
        """The route of an episode cut after tick `t` in a loop of `lam` ticks, as running it
        on to `max_steps` records it: the loop's entries again, then the final pose (a
        timeout: the state the loop is in at `max_steps`)."""
        route = self.route
        for k in range(t + 1, max_steps):
            route.append({**route[k - lam], "steps": k})
        last = route[max_steps - lam]
        tick_only = ("action", "guided", "on_path", "branch")
        final = {k: v for k, v in last.items() if k not in tick_only}
        route.append({**final, "steps": max_steps, "end": TIMEOUT})


def run_greedy(
    world: World,
    agent: Agent,
    rewards: Rewards,
    scenarios: list[Scenario],
    *,
    seed: int,
    record_env: int | None = None,
    cut_loops: bool = True,
    optimal_memo: dict | None = None,
) -> dict:
    """Run one greedy episode in each of the world's envs from a fresh `world.reset()`; returns
    the metrics (rates, steps, returns, optimal steps per episode, cut episodes; per scenario
    with more than one).

    `seed` seeds the policy's generator. `record_env`: the result also holds that env's `route`
    (the module docstring). `cut_loops`: stop the episodes that loop (same results). With the
    world's `backend` fused, the episodes run compiled (`learning/fused_greedy.py`; the same
    numbers), else tick by tick on tensors. `optimal_memo`: a dict kept across evaluations of
    this world, holding the optimal steps per start (mover phases) it has searched.
    """
    obs = world.reset()
    st = world.state
    at0, dir0, wait0 = st.mover_at.clone(), st.mover_dir.clone(), st.mover_wait.clone()
    keys0 = st.draw_key.clone()
    # a repeated state is a loop only where the movers' next states follow from their states
    cut = cut_loops and loop_cut_applies(agent) and not world.stochastic
    played = None
    if world.backend == "fused":
        played = _fused_episodes(world, agent, rewards, scenarios, obs, cut, record_env)
    if played is None:
        played = _torch_episodes(world, agent, rewards, scenarios, obs, seed, cut, record_env)
    steps, outcome, returns, hit, cut_envs, route = played
    if optimal_memo is None:
        optimal = start_optima(world, scenarios, at0, dir0, wait0, keys0)
    else:  # the same starts again (a periodic evaluation): the same search, done once
        start = tuple(t.numpy().tobytes() for t in (at0, dir0, wait0, keys0))
        if start not in optimal_memo:
            optimal_memo.clear()
            optimal_memo[start] = start_optima(world, scenarios, at0, dir0, wait0, keys0)
        optimal = optimal_memo[start]
    success = (outcome == SUCCESS).numpy()
    collided = ((outcome == COLLISION) | hit).numpy()
    st = steps.numpy()
    # steps, optimal steps and their ratio over the same episodes: the successful ones
    ok = success & (optimal > 0)
    # feasible: a collision-free route existed (the optimum, in hindsight where movers draw)
    feasible = optimal > 0
    result = {
        "success_rate": float(success.mean()),
        "feasible_rate": float(feasible.mean()),
        "success_feasible": float(success[feasible].mean()) if feasible.any() else None,
        "collision_feasible": float(collided[feasible].mean()) if feasible.any() else None,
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
        "cut_rule": CUT_RULE if cut else "off",
    }
    if len(scenarios) > 1:
        scen = world.scenario_of_env.numpy()
        result["per_scenario"] = [
            {
                "scenario": s.name,
                "episodes": int((scen == i).sum()),
                # None for a world no evaluation episode ran on (more worlds than episodes)
                "success_rate": float(success[scen == i].mean()) if (scen == i).any() else None,
                "collision_rate": float(collided[scen == i].mean()) if (scen == i).any() else None,
            }
            for i, s in enumerate(scenarios)
        ]
    if route is not None:
        result["route"] = route
    return result


def _torch_episodes(world, agent, rewards, scenarios, obs, seed, cut_loops, record_env):
    """The greedy episodes tick by tick on tensors: (steps, outcome, returns, hit, cut envs,
    route or None)."""
    n = world.num_envs
    rng = MTState(seed)  # epsilon 0: drawn (as in training), not used
    finished = torch.zeros(n, dtype=torch.bool)
    steps = torch.zeros(n, dtype=torch.int64)
    outcome = torch.zeros(n, dtype=torch.int64)
    returns = torch.zeros(n)
    hit = torch.zeros(n, dtype=torch.bool)  # any collision, also where collisions do not end it
    recorder = None
    if record_env is not None:
        recorder = RouteRecorder(world, scenarios, agent.name, record_env)
    cut = LoopCut(world, n) if cut_loops else None
    cut_envs = torch.zeros(n, dtype=torch.bool)
    t = 0
    while not bool(finished.all()):
        states = agent.encode(obs)
        decision = agent.act(obs, states, 0.0, rng)
        if recorder is not None and not bool(finished[record_env]):
            recorder.tick(obs.cell, decision.actions, decision.guided)
        res = world.step(decision.actions)
        r = rewards(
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
        if recorder is not None and bool(newly[record_env]):
            recorder.end(res)
        if cut is not None:
            closed = cut.tick(t, r, ~finished)
            if bool(closed.any()):
                steps = torch.where(closed, world.env_max_steps, steps)
                outcome = torch.where(closed, TIMEOUT, outcome)
                finished |= closed
                cut_envs |= closed
                if recorder is not None and bool(closed[record_env]):
                    _, lam, _ = cut.loops[record_env]
                    recorder.loop_to(t, lam, int(world.env_max_steps[record_env]))
        t += 1
    if cut is not None:
        cut.fill_returns(returns, world.env_max_steps)
    route = recorder.route if recorder is not None else None
    return steps, outcome, returns, hit, cut_envs, route


def _fused_episodes(world, agent, rewards, scenarios, obs, cut_loops, record_env):
    """The greedy episodes compiled (`fused_greedy.greedy_episodes`), as `_torch_episodes`
    returns them; None where the compiled tick does not know the agent."""
    try:
        played = fg.greedy_episodes(
            world, agent, rewards, agent.encode(obs), cut=cut_loops,
            ring=LoopCut.ring_size(world.num_envs), record_env=record_env,
        )  # fmt: skip
    except FusedUnavailable:
        return None
    route = None
    if record_env is not None:
        route = RouteRecorder.from_trace(world, scenarios, agent.name, record_env, played)
    t = torch.from_numpy
    return (
        t(played.steps), t(played.outcome), t(played.returns), t(played.hit),
        t(played.loop[:, 0] >= 0), route,
    )  # fmt: skip


def start_optima(
    world: World,
    scenarios: list[Scenario],
    at0: torch.Tensor,
    dir0: torch.Tensor,
    wait0: torch.Tensor | None = None,
    keys0: torch.Tensor | None = None,
) -> np.ndarray:
    """Per env, the fewest steps from its start with its movers' first states (-1: none).
    Where a scenario's movers draw or wait (`wait0`, `keys0`: the episodes' first waits and
    draw keys), the hindsight optimum on the episodes' replayed mover trajectories."""
    optimal = np.full(world.num_envs, -1, dtype=np.int64)
    for i, scen in enumerate(scenarios):
        envs = (world.scenario_of_env == i).nonzero().squeeze(1)
        limit = int(world.max_steps[i])
        if scen.movers and not all(mv.deterministic and mv.period == 1 for mv in scen.movers):
            if wait0 is None or keys0 is None:
                raise ValueError(f"{scen.name}: stochastic movers need the episodes' draw keys")
            m = len(scen.movers)
            cells = np.empty((len(envs), limit + 1, world.num_movers), dtype=np.int64)
            mover_trajectories(
                world.tables, envs.numpy(), *(t.contiguous().numpy() for t in (at0, dir0, wait0)),
                keys0.contiguous().numpy(), cells,
            )  # fmt: skip
            cells = cells[:, :, :m]
            r, c = world.row_col(cells)
            flat = np.where(cells >= 0, r * scen.width + c, -1)
            optimal[envs.numpy()] = hindsight_optimal_steps(scen, flat, limit)
        elif scen.movers:
            m = len(scen.movers)
            optimal[envs.numpy()] = np.asarray(
                optimal_steps_batch(
                    scen, at0[envs, :m].numpy(), dir0[envs, :m].numpy(), max_steps=limit
                )
            )
        else:
            best = optimal_steps(scen)
            optimal[envs.numpy()] = -1 if best is None else best
    return optimal
