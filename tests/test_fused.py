"""The fused tick (`learning/fused_tick.py`, `world/fused_step.py`; `backend=fused`) against the
torch tick, bit for bit.

Each case runs `TrainLoop` twice from the same config, once per backend, with a decaying
epsilon (greedy decisions on a table the run has already changed), and asserts after every
tick that the episodes that ended agree, and at checkpoints that the world state, both random
states (`MTState`), the encoded states, the running returns and the whole Q-table are identical.
The torch tick itself is checked against the plain-Python reference in `test_reference.py`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from hybridq.config.build import build
from hybridq.config.schema import ConfigError, compose_config, validate
from hybridq.learning.fused_tick import FusedTick, FusedUnavailable
from hybridq.learning.loop import TrainLoop
from hybridq.learning.qtable import QTable
from hybridq.world.draws import MTState
from hybridq.world.state import STATE_FIELDS

MOVINGAI = Path(__file__).resolve().parents[1] / "hybridq" / "maps" / "movingai"

# (overrides, envs, ticks): every agent, static and dynamic maps, the options that change a tick.
CASES = {
    "static8-q": (["env=static8", "agent=q"], 16, 600),
    "dynamic35-walkers-hybrid": (["env=dynamic35_walkers", "agent=hybrid"], 64, 500),
    "hospital-hybrid": (["env=hospital", "agent=hybrid"], 64, 500),
    "dynamic35-hybrid-shaped": (
        ["env=dynamic35", "agent=hybrid", "agent.reward=shaped", "agent.learn_guided=true"],
        97,
        500,
    ),
    "dynamic5x16-q-shaped-no-end": (
        [
            "env=dynamic5x16",
            "agent=q",
            "agent.reward=shaped",
            "agent.gamma=0.9",
            "env.collision_ends_episode=false",
            "env.max_steps=30",
        ],
        32,
        600,
    ),  # fmt: skip
    "corridor20-regions-shaped": (
        ["env=corridor20", "agent=regions", "agent.reward=shaped", "agent.gamma=0.95"],
        32,
        600,
    ),
    "static8-q-unit-safe": (["env=static8", "agent=q", "agent.reward=unit_safe"], 16, 400),
    "room32-hybrid-avoid-movers": (
        [
            "env=movingai_room32",
            "agent=hybrid",
            "agent.blind_moves=avoid",
            "agent.danger_source=movers",
            "agent.features=[heading,sensors,prev_sensors,goal_direction,progress,lane_ahead]",
        ],
        48,
        500,
    ),
    "room32-hybrid-ahead": (
        [
            "env=movingai_room32",
            "agent=hybrid",
            "agent.features=[sensors,guide_move,lane_ahead,lane_here,mover_ahead]",
        ],
        48,
        600,
    ),
    "room32-hybrid-ahead-take": (
        [
            "env=movingai_room32",
            "agent=hybrid",
            "agent.blind_moves=take",
            "agent.features=[heading,prev_sensors,mover_ahead,guide_move,lane_here]",
        ],
        48,
        500,
    ),
    "room32-hybrid-check": (
        ["env=movingai_room32", "agent=hybrid", "agent.blind_moves=check"],
        48,
        600,
    ),
    "empty8-hybrid-check-absolute6": (
        [
            "env=movingai_empty8",
            "agent=hybrid",
            "agent.blind_moves=check",
            "agent.actions=absolute6",
        ],
        32,
        500,
    ),
    "static35-hybrid-any": (["env=static35", "agent=hybrid", "agent.danger_source=any"], 64, 400),
    "dynamic35-hybrid": (["env=dynamic35", "agent=hybrid"], 97, 500),
    "dynamic35-q-no-end": (
        ["env=dynamic35", "agent=q", "env.collision_ends_episode=false", "env.max_steps=150"],
        32,
        400,
    ),
    "dynamic35-hybrid-fixed": (
        ["env=dynamic35", "agent=hybrid", "env.mover_phase=fixed", "agent.learn_guided=true"],
        32,
        400,
    ),
    "dynamic5x16-hybrid-gamma": (
        ["env=dynamic5x16", "agent=hybrid", "agent.gamma=0.9", "agent.alpha=0.3"],
        64,
        600,
    ),
    "dynamic5x16-hybrid-absolute6": (
        [
            "env=dynamic5x16",
            "agent=hybrid",
            "agent.actions=absolute6",
            "agent.free_space=nearest_node",
            "agent.features=[position,heading,sensors,path_heading]",
        ],
        16,
        600,
    ),
    "dynamic5x16-q-options": (
        ["env=dynamic5x16", "agent=q", "agent.turn_moves=false", "env.max_steps=20"],
        16,
        600,
    ),
    "dynamic5x16-area": (["env=dynamic5x16", "agent=hybrid", "agent.reward=area"], 16, 400),
    "corridor20-regions": (["env=corridor20", "agent=regions"], 24, 600),
}


def loop_of(overrides: list[str], envs: int, backend: str, table: QTable | None = None):
    cfg = compose_config([*overrides, f"num_envs={envs}", f"backend={backend}"])
    return TrainLoop(cfg, build(cfg, table=table))


def same_rng(a: MTState, b: MTState) -> bool:
    return np.array_equal(a.key, b.key) and int(a.pos[0]) == int(b.pos[0])


def assert_same(a: TrainLoop, b: TrainLoop, where: str) -> None:
    for key in STATE_FIELDS:
        assert torch.equal(getattr(a.world.state, key), getattr(b.world.state, key)), (where, key)
    assert same_rng(a.world.rng, b.world.rng), where
    assert same_rng(a.rng, b.rng), where
    assert torch.equal(a.states, b.states), where
    assert torch.equal(a.episode_return, b.episode_return), where
    assert torch.equal(a.table.values, b.table.values), where
    assert (a.ticks, a.env_steps, a.episodes_ended) == (b.ticks, b.env_steps, b.episodes_ended)


def tick_together(loops: list[TrainLoop], ticks: int, epsilon: float) -> None:
    for _ in range(ticks):
        for loop in loops:
            loop.tick(epsilon)


def run_both(a: TrainLoop, b: TrainLoop, ticks: int) -> dict[str, int]:
    """Tick both loops `ticks` times (epsilon 0.9 -> 0.05); returns counts to check coverage."""
    seen = {"episodes": 0, "outcomes": set(), "writes": 0}
    for t in range(ticks):
        eps = 0.05 + 0.85 * max(0.0, 1 - 2 * t / ticks)  # the second half is nearly greedy
        before = b.table.values.clone() if t % 50 == 0 else None
        fa, fb = a.tick(eps), b.tick(eps)
        assert (fa is None) == (fb is None), t
        if fa is not None:
            for field in ("returns", "steps", "outcomes", "envs"):
                x, y = getattr(fa, field), getattr(fb, field)
                assert x.dtype == y.dtype and x.tolist() == y.tolist(), (t, field)
            seen["episodes"] += len(fa.returns)
            seen["outcomes"].update(fa.outcomes.tolist())
        if before is not None:
            seen["writes"] += int((b.table.values != before).sum())
        if t % 100 == 99:
            assert_same(a, b, f"tick {t}")
    assert_same(a, b, "end")
    return seen


@pytest.mark.parametrize("case", list(CASES))
def test_fused_tick_is_bit_identical_to_torch(case):
    overrides, envs, ticks = CASES[case]
    torch_loop, fused_loop = loop_of(overrides, envs, "torch"), loop_of(overrides, envs, "fused")
    assert torch_loop.fused is None and fused_loop.fused is not None
    seen = run_both(torch_loop, fused_loop, ticks)
    assert seen["episodes"] > 0
    if case != "static35-hybrid-any":
        assert seen["writes"] > 0  # the table really changes under both


@pytest.mark.parametrize(
    "case", ["dynamic35-hybrid", "corridor20-regions", "dynamic35-walkers-hybrid"]
)
def test_parallel_fused_tick_is_bit_identical_to_torch(case, two_threads):
    from hybridq.world import kernels

    assert (kernels.max_threads(8) > 1) == (kernels.numba.config.NUMBA_NUM_THREADS > 1)
    overrides, envs, ticks = CASES[case]
    run_both(loop_of(overrides, envs, "torch"), loop_of(overrides, envs, "fused"), ticks)


@pytest.mark.parametrize("backend", ["torch", "fused"])
def test_tick_into_writes_the_episodes_tick_returns(backend):
    """`tick_into` (what `train` runs) writes each tick's ended episodes into the records'
    buffer from its fill mark on, and leaves the mark: the same episodes, in the same order,
    as `tick` returns for the same run; the loops stay identical."""
    from hybridq.records.train_records import EpisodeBuffer

    overrides = ["env=dynamic5x16", "agent=hybrid"]
    a, b = loop_of(overrides, 24, backend), loop_of(overrides, 24, backend)
    sink = EpisodeBuffer(100 + 24)
    sink.n = 7  # episodes before: untouched
    sink.returns[:7] = -1.0
    seen, cleared = 0, False
    for t in range(400):
        eps = 0.9 if t < 200 else 0.05
        want, n = a.tick(eps), b.tick_into(eps, sink)
        assert n == (0 if want is None else len(want.returns)), t
        assert cleared or sink.returns[:7].tolist() == [-1.0] * 7, t
        if n:
            at = sink.n
            for field in ("returns", "steps", "outcomes", "envs"):
                got = getattr(sink, field)[at : at + n]
                assert got.tolist() == getattr(want, field).tolist(), (t, field)
            sink.took(n - (t % 2))  # a caller may take fewer (the run's last episodes)
            seen += n
            if sink.n > 100:
                sink.clear()
                cleared = True
    assert seen > 100 and cleared
    assert_same(a, b, "end")
    sink.n = len(sink.returns) - 23  # no room for a tick's 24 episodes
    with pytest.raises(ValueError, match="no room for 24 episodes"):
        b.tick_into(0.5, sink)


# A Moving AI map with four start/goal pairs and a mover (per-env frame offsets)
ROOM32_FOUR_STARTS = [
    "env=movingai",
    f"env.map={MOVINGAI / 'room-32-32-4.map'}",
    f"env.scen={MOVINGAI / 'room-32-32-4-even-1.scen'}",
    "env.scen_lines=[0,3,7,11]",
    "env.movers=[{cell: [5, 2], axis: h, direction: 1, patrol: [1, 7]}]",
]


def test_fused_tick_with_several_scenarios():
    """Moving AI map, four start/goal pairs trained together: per-env frame offsets."""
    overrides = [*ROOM32_FOUR_STARTS, "agent=hybrid", "agent.danger_source=any"]
    seen = run_both(loop_of(overrides, 40, "torch"), loop_of(overrides, 40, "fused"), 500)
    assert seen["episodes"] > 0 and seen["writes"] > 0


def test_fused_tick_float64_table():
    def table():
        cfg = compose_config(["env=dynamic5x16", "agent=q", "num_envs=8"])
        parts = build(cfg)
        return QTable(parts.encoder.num_states, parts.world.num_actions, dtype=torch.float64)

    a = loop_of(["env=dynamic5x16", "agent=q", "agent.gamma=0.95"], 8, "torch", table())
    b = loop_of(["env=dynamic5x16", "agent=q", "agent.gamma=0.95"], 8, "fused", table())
    assert b.table.dtype == torch.float64
    run_both(a, b, 300)


def test_fused_tick_continues_from_a_restored_state():
    """A checkpoint's state loaded into a new loop (new tensors) continues exactly."""
    overrides = ["env=dynamic35", "agent=hybrid"]
    whole, first = loop_of(overrides, 32, "torch"), loop_of(overrides, 32, "fused")
    tick_together([whole, first], 150, 0.5)
    ckpt = first.state_dict()
    ckpt["episodes_done"] = first.episodes_ended
    second = loop_of(overrides, 32, "fused", table=first.table)
    second.load_state_dict(ckpt)
    run_both(whole, second, 150)


def test_fused_tick_follows_draws_from_its_random_states_between_ticks():
    """The fused tick draws from the loop's and the world's `MTState` in place: draws and seeds
    through `loop.rng` and `world.seed` between ticks (long stretches of ticks without any)
    come out as the torch tick's."""
    overrides = ["env=dynamic35", "agent=hybrid"]
    a, b = loop_of(overrides, 32, "torch"), loop_of(overrides, 32, "fused")
    for k in range(6):
        tick_together([a, b], 60, 0.5)
        for loop in (a, b):
            if k % 3 == 0:
                loop.rng.uniform(7)
            elif k % 3 == 1:
                loop.world.rng.uniform(5)
            else:
                loop.world.seed(k)
                loop.rng.seed(100 + k)
    tick_together([a, b], 60, 0.5)
    assert_same(a, b, "end")


def test_fused_world_step_follows_draws_from_its_random_state_between_steps():
    """`World.step` (fused) draws the resets' random phases from the world's `MTState` in
    place, and so sees draws made between steps."""
    worlds = []
    for backend in ("torch", "fused"):
        cfg = compose_config(["env=dynamic35", "agent=q", "num_envs=8", f"backend={backend}"])
        worlds.append(build(cfg).world)
        worlds[-1].reset()
    g = torch.Generator().manual_seed(2)
    for t in range(300):
        actions = torch.randint(0, worlds[0].num_actions, (8,), generator=g)
        for w in worlds:
            w.step(actions)
            if t % 75 == 74:
                w.rng.uniform(3)
    a, b = worlds
    for k in STATE_FIELDS:
        assert torch.equal(getattr(a.state, k), getattr(b.state, k)), k
    assert same_rng(a.rng, b.rng)


def test_fused_loop_observation_is_the_torch_loops():
    """The fused loop builds `obs` only when asked (its kernel encodes the next states): asked
    after any number of ticks, it is the torch loop's observation, `mover_ahead` included."""
    overrides = ["env=dynamic35", "agent=hybrid"]
    a, b = loop_of(overrides, 24, "torch"), loop_of(overrides, 24, "fused")
    for ticks in (1, 7, 40):
        tick_together([a, b], ticks, 0.4)
        for key in ("cell", "heading", "sensors", "prev_sensors", "mover_ahead"):
            assert torch.equal(getattr(a.obs, key), getattr(b.obs, key)), (ticks, key)
        assert torch.equal(a.agent.encode(b.obs), b.states)


def test_fused_tick_leaves_the_torch_world_consistent():
    """After fused ticks, the torch World.step sees the state the kernel wrote in place."""
    overrides = ["env=dynamic35", "agent=hybrid"]
    a, b = loop_of(overrides, 16, "torch"), loop_of(overrides, 16, "fused")
    b.world.backend = "torch"  # World.step of both loops' worlds: the torch step
    for loop in (a, b):  # a torch step first
        res = loop.world.step(torch.zeros(16, dtype=torch.int64))
        loop.obs, loop.states = res.obs, loop.agent.encode(res.obs)
    tick_together([a, b], 40, 0.3)
    actions = torch.randint(0, a.world.num_actions, (16,), generator=torch.Generator())
    ra, rb = a.world.step(actions), b.world.step(actions)
    for key in ("cell", "heading", "sensors", "prev_sensors"):
        assert torch.equal(getattr(ra.obs, key), getattr(rb.obs, key)), key
    assert torch.equal(ra.outcome, rb.outcome)


def test_unknown_agent_class_falls_back_to_torch(caplog):
    from hybridq.learning.agents import HybridAgent

    class MyHybrid(HybridAgent):  # a user's extension: its act() must be the one that runs
        pass

    cfg = compose_config(["env=static8", "agent=hybrid", "num_envs=4"])
    parts = build(cfg)
    parts.agent = MyHybrid(parts.world, parts.encoder, parts.table)
    with pytest.raises(FusedUnavailable, match="MyHybrid"):
        FusedTick(parts.world, parts.agent, parts.table, parts.rewards, 0.1, 1.0)
    loop = TrainLoop(cfg, parts)
    assert loop.fused is None and "using the torch tick" in caplog.text
    loop.tick(0.5)


WORLD_CASES = [
    ["env=dynamic35", "agent=hybrid"],
    ["env=dynamic5x16", "agent=q", "agent.turn_moves=false", "env.max_steps=25"],
    ["env=dynamic5x16", "agent=hybrid", "agent.actions=absolute6", "env.mover_phase=fixed"],
    ["env=dynamic35", "agent=q", "env.collision_ends_episode=false", "env.max_steps=60"],
    ["env=static8", "agent=q"],
    ["env=corridor20", "agent=regions"],
]


@pytest.mark.parametrize(
    ("overrides", "threads", "num_envs"),
    [(o, 1, 48) for o in WORLD_CASES]
    + [(WORLD_CASES[0], 2, 48)]  # 2: the kernel on two threads
    + [(o, 1, 1) for o in WORLD_CASES[:2]],  # one env: most ticks reset none
    ids=lambda v: "-".join(v) if isinstance(v, list) else str(v),
)
def test_fused_world_step_is_bit_identical_to_torch(overrides, threads, num_envs, monkeypatch):
    """`World.step` alone (random actions, auto-resets): every `StepResult` field, each tick."""
    from hybridq.world import kernels

    monkeypatch.setattr(kernels, "PARALLEL_MIN_ENVS", 1)  # threads=2: on both threads
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        check_world_steps(overrides, num_envs)
    finally:
        torch.set_num_threads(before)


def _result_fields(res) -> dict:
    out = {k: getattr(res, k) for k in ("terminated", "truncated", "outcome", "collided")}
    out["episode_steps"] = res.episode_steps
    out["done"] = res.done
    for o in ("obs", "next_obs"):
        for k in ("cell", "heading", "sensors", "prev_sensors", "mover_ahead"):
            out[f"{o}.{k}"] = getattr(getattr(res, o), k)
    return out


def check_world_steps(overrides: list[str], num_envs: int = 48) -> None:
    worlds = {}
    for backend in ("torch", "fused"):
        cfg = compose_config([*overrides, f"num_envs={num_envs}", f"backend={backend}"])
        worlds[backend] = build(cfg).world
        worlds[backend].reset()
    a, b = worlds["torch"], worlds["fused"]
    assert (a.backend, b.backend) == ("torch", "fused")
    g = torch.Generator().manual_seed(1)
    kept, unread = [], []
    resets = quiet = 0
    for t in range(400):
        actions = torch.randint(0, a.num_actions, (num_envs,), generator=g)
        ra, rb = a.step(actions), b.step(actions)
        fa = _result_fields(ra)
        if t % 41 == 5:  # read only after later steps: still this step's
            unread.append((rb, {k: None if v is None else v.clone() for k, v in fa.items()}))
            continue
        fb = _result_fields(rb)
        for k, v in fa.items():
            w = fb[k]
            assert (v is None and w is None) or torch.equal(v, w), (t, k)
        for k in STATE_FIELDS:
            assert torch.equal(getattr(a.state, k), getattr(b.state, k)), (t, k)
        assert same_rng(a.rng, b.rng), t
        n = int(ra.done.sum())
        resets, quiet = resets + n, quiet + (n == 0)
        if t % 37 == 0:
            kept.append((fb, {k: None if v is None else v.clone() for k, v in fb.items()}))
    assert resets > 0 and (num_envs > 1 or quiet > 0)
    # a result is a snapshot: later steps make new tensors, as the torch step does
    for fields, copies in kept:
        for k, v in fields.items():
            assert (v is None and copies[k] is None) or torch.equal(v, copies[k]), k
    for res, torch_fields in unread:
        for k, v in _result_fields(res).items():
            w = torch_fields[k]
            assert (v is None and w is None) or torch.equal(v, w), k


def _torch_and_fused_dynamic35(num_envs: int) -> tuple:
    """Two reset dynamic35 worlds (agent q), backend torch and fused."""
    worlds = []
    for backend in ("torch", "fused"):
        cfg = compose_config(
            ["env=dynamic35", "agent=q", f"num_envs={num_envs}", f"backend={backend}"]
        )
        worlds.append(build(cfg).world)
        worlds[-1].reset()
    return tuple(worlds)


def _assert_same_results(ra, rb, t: int) -> None:
    fb = _result_fields(rb)
    for k, v in _result_fields(ra).items():
        assert (v is None and fb[k] is None) or torch.equal(v, fb[k]), (t, k)


def test_fused_world_step_follows_a_state_set_by_hand():
    """A state changed by hand (a field set, or written in place) is what the next step starts
    from."""
    a, b = _torch_and_fused_dynamic35(4)
    actions = np.array([1, 2, 0, 1])  # numpy actions, as the Gymnasium wrapper passes them
    ra, rb = a.step(actions), b.step(torch.from_numpy(actions))
    _assert_same_results(ra, rb, -1)
    assert rb.obs.mover_ahead is None and ra.obs.mover_ahead is None
    for world in (a, b):  # by hand: one field set, one written in place
        world.state.cell = world.state.cell.clone().fill_(int(world.state.cell[0]))
        world.state.heading[1:] = 3
    for t in range(30):
        acts = torch.tensor([(t + k) % 5 for k in range(4)])
        ra, rb = a.step(acts), b.step(acts.numpy())
        _assert_same_results(ra, rb, t)
        for k in STATE_FIELDS:
            assert torch.equal(getattr(a.state, k), getattr(b.state, k)), (t, k)


def test_fused_world_step_reads_actions_of_any_layout_as_the_torch_step():
    """Actions of other dtypes, strided views and numpy arrays give the torch step's results."""
    a, b = _torch_and_fused_dynamic35(3)
    for t in range(40):
        plain = torch.tensor([(t * 3 + k) % 5 for k in range(3)])
        form = t % 5
        if form == 0:
            given = plain
        elif form == 1:
            given = torch.stack([plain, plain.flip(0)], 1)[:, 0]  # a strided view
        elif form == 2:
            given = plain.to(torch.int32)
        elif form == 3:
            given = plain.numpy().astype(np.int32)
        else:
            given = torch.cat([torch.tensor([9]), plain])[1:]  # an offset into a storage
        ra, rb = a.step(plain), b.step(given)
        _assert_same_results(ra, rb, t)
        unchanged = torch.as_tensor(given).to(torch.int64)
        assert torch.equal(unchanged, plain), t  # the caller's actions are left as they were


def test_fused_world_step_rejects_out_of_range_actions():
    cfg = compose_config(["env=static8", "agent=q", "num_envs=3", "backend=fused"])
    world = build(cfg).world
    world.reset()
    before = world.state.clone()
    with pytest.raises(ValueError, match="action 7 of env 1 is out of range 0..4"):
        world.step(torch.tensor([0, 7, 1]))
    for k in STATE_FIELDS:  # nothing half-done
        assert torch.equal(getattr(before, k), getattr(world.state, k)), k


def test_backend_is_validated():
    from hydra.errors import ConfigCompositionException

    from hybridq.config.schema import plain_config

    with pytest.raises(ConfigCompositionException, match="backend=gpu"):
        compose_config(["backend=gpu"])  # typed: refused while composing
    cfg = plain_config(compose_config([]))  # a saved config is plain: validate checks it
    cfg["backend"] = "gpu"
    with pytest.raises(ConfigError, match="backend: 'gpu' is not allowed; choose one of: fused"):
        validate(cfg)
