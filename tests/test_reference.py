"""The batched tick (World + agent + rewards + QTable, as in TrainLoop) against the
plain-Python per-env reference (`hybridq/learning/reference.py`), tick by tick.

Both sides get the same random numbers: before each batched call the harness saves the
`MTState` and replays the same draws on a copy in numpy's `MT19937` (B uniforms then B actions
for the agent's epsilon-greedy, SPEC 7; n * M uniforms twice for the mover phases of the n envs
that reset in a tick, SPEC 2), and hands them to the reference as plain floats. The copy must
end in the same state as the batched run's, so the batched code drew exactly those numbers.

Asserted identical per env per tick: action, guided and learn flags, reward, the successor's
cell, heading, readings and previous readings, outcome, terminated/truncated/collided, episode
steps, the state index of the successor and of the observation after the auto-reset, the mover
phases, and every Q-table entry the tick's (jointly averaged) update wrote; at the end the whole
table.
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch

from hybridq.config.build import build
from hybridq.config.schema import compose_config
from hybridq.learning.qtable import epsilon_at
from hybridq.learning.reference import RefBatch, f32, ref_config
from hybridq.world.draws import MTState
from hybridq.world.frame import PAD


class Replay:
    """Draws the same numbers as an `MTState` from a saved state, through numpy's `MT19937`
    (not hybridq's kernels): here, and for the reference twins of test_world.py's worlds."""

    def __init__(self, source: MTState) -> None:
        self.source = source
        self.copy = np.random.MT19937()

    def save(self) -> None:
        state = {"key": self.source.key.copy(), "pos": int(self.source.pos[0])}
        self.copy.state = {"bit_generator": "MT19937", "state": state}

    def check(self) -> None:
        state = self.copy.state["state"]
        same = np.array_equal(state["key"], self.source.key) and state["pos"] == self.source.pos[0]
        assert same, "draw count differs"

    def uniform(self, n: int) -> list[float]:
        words = self.copy.random_raw(n)
        return ((words & 0xFFFFFF) * 2.0**-24).astype(np.float32).tolist()

    def act(self, b: int, num_actions: int) -> list[tuple[float, int]]:
        u = self.uniform(b)
        r = (self.copy.random_raw(b) % num_actions).tolist()
        return list(zip(u, r, strict=True))

    def phases(self, m: int):
        def draw(n: int):
            u_along, u_flip = self.uniform(n * m), self.uniform(n * m)
            return [
                list(zip(u_along[i * m : (i + 1) * m], u_flip[i * m : (i + 1) * m], strict=True))
                for i in range(n)
            ]

        return draw


def scenario_cells(world, cell: torch.Tensor) -> list[tuple[int, int]]:
    r = (cell // world.frame_width - PAD).tolist()
    c = (cell % world.frame_width - PAD).tolist()
    return list(zip(r, c, strict=True))


def readings(x: torch.Tensor) -> list[tuple[int, int, int]]:
    return [tuple(v) for v in x.tolist()]


def check_obs(world, obs, states, ref: RefBatch, when: str) -> None:
    cells = scenario_cells(world, obs.cell)
    heads, sens, prev = obs.heading.tolist(), readings(obs.sensors), readings(obs.prev_sensors)
    st = world.state
    at, direction, wait = st.mover_at.tolist(), st.mover_dir.tolist(), st.mover_wait.tolist()
    s = states.tolist()
    for i, env in enumerate(ref.envs):
        got = (cells[i], heads[i], sens[i], prev[i], s[i])
        assert got == (env.cell, env.heading, env.sensors, env.prev, env.s), (when, i)
        assert list(zip(at[i], direction[i], wait[i], strict=True)) == env.phase, (
            when,
            i,
        )


def check_table(table, ref: RefBatch) -> None:
    values = table.values
    nonzero = values.nonzero().tolist()
    ref_nonzero = {
        (s, a) for s, row in ref.q.items() for a, v in enumerate(row) if v != 0.0
    }  # fmt: skip
    assert {(s, a) for s, a in nonzero} == ref_nonzero
    if ref.q:
        states = list(ref.q)
        assert values[states].tolist() == [ref.q[s] for s in states]


def run_pair(overrides: list[str], num_envs: int, ticks: int, backend: str = "torch") -> dict:
    """Step the batched parts (with `World.step` of `backend`) next to the reference."""
    cfg = compose_config([*overrides, f"num_envs={num_envs}", f"backend={backend}"])
    parts = build(cfg)
    world, agent, table = parts.world, parts.agent, parts.table
    a = cfg.agent
    total = int(a.episodes)
    rng = MTState(int(cfg.seed))
    act_replay, world_replay = Replay(rng), Replay(world.rng)
    phases = world_replay.phases(world.num_movers)

    rcfg = ref_config(cfg)
    rcfg.grid_height, rcfg.grid_width = world.height, world.width
    ref = RefBatch.build(parts.scenarios, num_envs, rcfg, seed=int(cfg.seed))

    world_replay.save()
    obs = world.reset()
    ref.reset(phases)
    world_replay.check()
    states = agent.encode(obs)
    check_obs(world, obs, states, ref, "reset")

    done_count, stats = 0, {"guided": 0, "table": 0, "done": 0, "written": 0, "dup": 0}
    for tick in range(ticks):
        epsilon = epsilon_at(done_count, parts.eps_start, a.eps_end, total)
        act_replay.save()
        decision = agent.act(obs, states, epsilon, rng)
        draws = act_replay.act(num_envs, world.num_actions)
        act_replay.check()

        world_replay.save()
        res = world.step(decision.actions)
        reward = parts.rewards(
            world.scenario_of_env, res.outcome, res.collided, decision.guided_reward,
            world.frame_offset + obs.cell, world.frame_offset + res.next_obs.cell,
        )  # fmt: skip
        next_states = agent.encode(res.next_obs)
        table.update(
            states, decision.actions, reward, next_states, res.terminated, decision.learn,
            a.alpha, a.gamma,
        )  # fmt: skip
        trans = ref.tick(epsilon, draws, phases)
        world_replay.check()

        nxt = res.next_obs
        got = zip(
            decision.actions.tolist(), decision.guided.tolist(), decision.learn.tolist(),
            reward.tolist(), scenario_cells(world, nxt.cell), nxt.heading.tolist(),
            readings(nxt.sensors), readings(nxt.prev_sensors), res.outcome.tolist(),
            res.terminated.tolist(), res.truncated.tolist(), res.collided.tolist(),
            res.episode_steps.tolist(), next_states.tolist(),
            strict=True,
        )  # fmt: skip
        for i, (g, t) in enumerate(zip(got, trans, strict=True)):
            expect = (
                t.action, t.guided, t.learn, t.reward, t.cell, t.heading, t.sensors,
                t.prev_sensors, t.outcome, t.terminated, t.truncated, t.collided,
                t.episode_steps, t.next_state,
            )  # fmt: skip
            assert g == expect, (tick, i, overrides)
        if ref.written:
            keys = list(ref.written)
            s_idx = torch.tensor([k[0] for k in keys])
            a_idx = torch.tensor([k[1] for k in keys])
            assert table.values[s_idx, a_idx].tolist() == list(ref.written.values()), tick

        obs = res.obs
        done = res.done
        n_done = int(done.sum())
        states = agent.encode(obs) if n_done else next_states
        check_obs(world, obs, states, ref, f"tick {tick}")
        done_count += n_done
        learners = [(t.state, t.action) for t in trans if t.learn]
        stats["guided"] += sum(t.guided for t in trans)
        stats["table"] += sum(not t.guided for t in trans)
        stats["done"] += n_done
        stats["written"] += len(ref.written)
        stats["dup"] += len(learners) - len(set(learners))
        if tick == ticks // 2:
            check_table(table, ref)
    check_table(table, ref)
    stats["episodes"] = done_count
    return stats


# (overrides, envs, ticks): every agent, static and dynamic shipped maps, several options.
# Short epsilon schedules (agent.episodes) so that most decisions are greedy on a table the run
# has already changed.
CASES = {
    "static8-q": (["env=static8", "agent=q", "agent.episodes=150"], 16, 900),
    "static35-hybrid": (["env=static35", "agent=hybrid", "agent.episodes=50"], 16, 400),
    "static35-hybrid-any": (
        ["env=static35", "agent=hybrid", "agent.danger_source=any", "agent.episodes=60"],
        24,
        800,
    ),
    "dynamic35-hybrid": (["env=dynamic35", "agent=hybrid", "agent.episodes=80"], 32, 900),
    "dynamic35-q": (["env=dynamic35", "agent=q", "agent.episodes=100"], 16, 600),
    "dynamic35-walkers-hybrid": (
        ["env=dynamic35_walkers", "agent=hybrid", "agent.episodes=80"],
        32,
        900,
    ),
    "hospital-hybrid": (["env=hospital", "agent=hybrid", "agent.episodes=80"], 32, 900),
    "dynamic5x16-hybrid-variants": (
        [
            "env=dynamic5x16",
            "agent=hybrid",
            "agent.danger_source=any",
            "agent.free_space=nearest_node",
            "agent.learn_guided=true",
            "agent.reward=unit",
            "agent.episodes=150",
        ],
        32,
        800,
    ),
    "dynamic5x16-hybrid-absolute6": (
        [
            "env=dynamic5x16",
            "agent=hybrid",
            "agent.actions=absolute6",
            "agent.gamma=0.9",
            "agent.features=[position,heading,sensors,path_heading]",
            "agent.episodes=150",
        ],
        16,
        600,
    ),
    "dynamic5x16-q-options": (
        [
            "env=dynamic5x16",
            "agent=q",
            "agent.turn_moves=false",
            "env.collision_ends_episode=false",
            "env.max_steps=40",
            "agent.episodes=100",
            "agent.alpha=0.3",
        ],
        16,
        600,
    ),
    "dynamic35-q-fixed-phase": (
        ["env=dynamic35", "agent=q", "env.mover_phase=fixed", "agent.episodes=100"],
        8,
        500,
    ),
    "corridor20-regions": (["env=corridor20", "agent=regions", "agent.episodes=100"], 24, 900),
    "dynamic35-hybrid-shaped": (
        [
            "env=dynamic35",
            "agent=hybrid",
            "agent.reward=shaped",
            "agent.gamma=0.95",
            "agent.learn_guided=true",
            "agent.episodes=80",
        ],
        32,
        900,
    ),
    "dynamic5x16-q-shaped-no-end": (
        [
            "env=dynamic5x16",
            "agent=q",
            "agent.reward=shaped",
            "agent.gamma=0.9",
            "env.collision_ends_episode=false",
            "env.max_steps=40",
            "agent.episodes=100",
        ],
        16,
        600,
    ),
    "room32-hybrid-avoid-movers": (
        [
            "env=movingai_room32",
            "agent=hybrid",
            "agent.blind_moves=avoid",
            "agent.danger_source=movers",
            "agent.features=[heading,sensors,prev_sensors,goal_direction,progress,lane_ahead]",
        ],
        16,
        600,
    ),
    "room32-hybrid-ahead": (
        [
            "env=movingai_room32",
            "agent=hybrid",
            "agent.features=[sensors,guide_move,lane_ahead,lane_here,mover_ahead]",
            "agent.episodes=60",
        ],
        16,
        600,
    ),
    "room32-hybrid-ahead-take": (
        [
            "env=movingai_room32",
            "agent=hybrid",
            "agent.blind_moves=take",
            "agent.features=[heading,prev_sensors,mover_ahead,guide_move,lane_here]",
            "agent.episodes=60",
        ],
        16,
        500,
    ),
    "room32-hybrid-check": (
        ["env=movingai_room32", "agent=hybrid", "agent.blind_moves=check", "agent.episodes=60"],
        16,
        700,
    ),
    "empty8-hybrid-check-absolute6": (
        [
            "env=movingai_empty8",
            "agent=hybrid",
            "agent.blind_moves=check",
            "agent.actions=absolute6",
            "agent.episodes=100",
        ],
        16,
        600,
    ),
    "empty8-hybrid-table": (
        ["env=movingai_empty8", "agent=hybrid", "agent.blind_moves=table", "agent.episodes=100"],
        16,
        500,
    ),
    "static8-q-unit-safe": (
        ["env=static8", "agent=q", "agent.reward=unit_safe", "agent.episodes=150"],
        16,
        600,
    ),
}


@pytest.mark.parametrize("backend", ["torch", "fused"])
@pytest.mark.parametrize("case", list(CASES))
def test_batched_tick_matches_reference(case, backend):
    """`World.step` of both backends (the fused training tick is checked against the torch one,
    bit for bit, in test_fused.py)."""
    overrides, envs, ticks = CASES[case]
    stats = run_pair(overrides, envs, ticks, backend)
    assert stats["episodes"] > 0
    if case == "static35-hybrid":  # danger_source=movers on a static map: always guided,
        assert stats["table"] == 0 and stats["written"] > 0  # and guided ticks learn
        return
    assert stats["written"] > 0 and stats["table"] > 0
    if "hybrid" in case or "regions" in case:
        assert stats["guided"] > 0  # both branches exercised


def test_large_frame_mover_path_matches_reference(monkeypatch):
    """Frames over `_REGION_MAX_FRAME` cells clamp mover offsets: same results."""
    import hybridq.world.tables

    monkeypatch.setattr(hybridq.world.tables, "_REGION_MAX_FRAME", 0)
    stats = run_pair(["env=dynamic5x16", "agent=hybrid", "agent.episodes=100"], 16, 400)
    assert stats["episodes"] > 0 and stats["written"] > 0


def test_duplicate_targets_are_averaged_like_the_batched_update():
    """Many envs in one state: the tick's duplicates (s, a) are averaged, not last-write-wins."""
    stats = run_pair(["env=static8", "agent=q", "agent.episodes=50"], 64, 60)
    assert stats["dup"] > 0


def test_f32_rounds_like_torch():
    x = torch.tensor([0.1, 1 / 3, 1e-8, 123456.789], dtype=torch.float64)
    assert [f32(v) for v in x.tolist()] == x.float().tolist()


def test_the_reference_loads_no_tick_code_of_the_batched_side():
    """The independent check: importing the reference loads neither backend's tick, nor the
    agents, encoding, rewards and Q-table it is compared with, nor torch."""
    batched = [
        "torch",
        "hybridq.world.batched",
        "hybridq.learning.fused_tick",
        "hybridq.learning.agents",
        "hybridq.learning.encoding",
        "hybridq.learning.rewards",
        "hybridq.learning.qtable",
    ]
    code = (
        "import sys, hybridq.learning.reference; "
        f"print([m for m in {batched!r} if m in sys.modules])"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
