"""The three policies of SPEC 7: `q`, `hybrid` and `regions`.

Each agent turns an observation into one action per env and says which ticks were guided
(taken from the A* direction field or a region instead of the Q-table) and which ticks update
the table. Epsilon-greedy draws are made for every env on every tick, so the random stream does
not depend on which branch an env took (an independent reference can replay it).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch

from hybridq.learning.choices import AGENTS, BLIND_MOVES, DANGER_SOURCES
from hybridq.learning.encoding import StateEncoder
from hybridq.learning.qtable import QTable
from hybridq.maps.choices import ACTION_NAMES_ABSOLUTE
from hybridq.maps.scenario import HEADING_DELTAS, Scenario
from hybridq.planning.lane_safe import ALONG_LANE_COST, blind_entry_penalty, lane_safe_costs
from hybridq.world.batched import World
from hybridq.world.draws import MTState
from hybridq.world.frame import PAD, SENSOR_CODES, action_tables
from hybridq.world.fused_step import movers_may_meet
from hybridq.world.state import Observation

# relative5 action that moves toward a wanted heading, indexed by (wanted - heading) mod 4:
# ahead -> forward, left -> turn_left, behind -> backward, right -> turn_right.
_RELATIVE_TOWARD = torch.tensor([0, 2, 1, 3])
# absolute6 action moving along an absolute heading: east right, north up, west left, south down.
_ABSOLUTE_TOWARD = torch.tensor([3, 0, 2, 1])
# The hybrid's guide values t per key: 0 no guidance, else 1 + the action toward the heading.
_GUIDE_VALUES = 5
# The regions agent's values per key: 0 outside every region, else 1 + the region action.
_REGION_VALUES = 8


class AgentTables(NamedTuple):
    """An agent's baked policy and its encoder's state table, as the compiled training tick
    (`learning/fused_tick.py`) reads them: int64 numpy arrays per key (frame cell, heading)."""

    state_table: np.ndarray  # [S * F * 4]: cell and heading features, weighted
    sensor_mul: int  # state multiplier of the sensor code
    prev_mul: int  # ... and of the previous tick's sensor code
    ahead_mul: int  # ... and of the mover_ahead prediction (0: not in the state)
    guide_key: np.ndarray  # [S * F * 4] (empty: no guidance, plain q)
    guide_mul: int  # guide index = guide_key[key] + guide_mul * sensor code
    guide_lut: np.ndarray  # guided action, -1 for the table
    blind_move: np.ndarray  # [4 * A]: the move enters an unsensed cell (empty: no check)
    hold_action: np.ndarray  # [4 * A]: the action instead, while a mover is beside it
    learn_guided: bool  # guided ticks update the table
    reward_guided: bool  # guided ticks earn the `guided` reward column (if the scheme has one)
    # a guided step forward hands over to the table where the state's mover_ahead (its digit:
    # state // ahead_mul % ahead_radix) says it collides (1) or may (3); 0: never
    ahead_radix: int = 0


def _numpy(t: torch.Tensor) -> np.ndarray:
    return np.ascontiguousarray(t.long().numpy())


@dataclass
class Decision:
    actions: torch.Tensor  # int64 [B]
    guided: torch.Tensor  # bool [B]: action came from the direction field or a region
    learn: torch.Tensor  # bool [B]: this tick updates the Q-table
    guided_reward: torch.Tensor  # bool [B]: this tick earns the scheme's `guided` reward


class Agent:
    """Plain epsilon-greedy Q-learning (the report's "simple Q-learning")."""

    name = "q"

    def __init__(
        self,
        world: World,
        encoder: StateEncoder,
        table: QTable,
        *,
        danger_threshold: int = 1,
        danger_source: str = "any",
        learn_guided: bool = False,
        blind_moves: str = "take",
    ) -> None:
        self.world = world
        self.encoder = encoder
        self.table = table
        self.danger_threshold = int(danger_threshold)
        if danger_source not in DANGER_SOURCES:
            raise ValueError(
                f"danger_source must be one of {DANGER_SOURCES}, not {danger_source!r}"
            )
        self.danger_source = danger_source
        self.learn_guided = bool(learn_guided)
        if blind_moves not in BLIND_MOVES:
            raise ValueError(f"blind_moves must be one of {BLIND_MOVES}, not {blind_moves!r}")
        self.blind_moves = blind_moves

    def encode(self, obs: Observation) -> torch.Tensor:
        """State indices `[B]` of an observation: `encoder.encode(world.features(obs, ...))`.

        Computed as one gather of a per-(frame cell, heading) table holding the weighted sum of
        the cell and heading features, plus the weighted sensor codes (`_state_table`).
        """
        fast = self._fast_encoder()
        if fast is None:
            own = self.key_features()
            values = self.world.features(obs, [f for f in self.encoder.features if f not in own])
            if own:
                key = (self.world.frame_offset + obs.cell) * 4 + obs.heading
                values.update({f: v.index_select(0, key) for f, v in own.items()})
            return self.encoder.encode(values)
        table, m_sensors, m_prev, m_ahead = fast
        key, code, prev = self.world.obs_codes(obs)
        idx = table.index_select(0, key)
        if m_sensors:
            idx.add_(code, alpha=m_sensors)
        if m_prev:
            idx.add_(prev, alpha=m_prev)
        if m_ahead:
            idx.add_(self.world.features(obs, ("mover_ahead",))["mover_ahead"], alpha=m_ahead)
        return idx

    def key_features(self) -> dict[str, torch.Tensor]:
        """State features the agent itself defines, per key (frame cell, heading); none here."""
        return {}

    def kernel_tables(self) -> AgentTables | None:
        """This agent's tables for the fused tick; None where the tick cannot reproduce it (a
        subclass, whose `act` may differ, or an encoder other than `StateEncoder`)."""
        if type(self) is not Agent:
            return None
        none = torch.zeros(0, dtype=torch.int64)
        return self._kernel_tables(none, 0, none, learn_guided=True, reward_guided=False)

    def _kernel_tables(
        self,
        guide_key: torch.Tensor,
        guide_mul: int,
        guide_lut: torch.Tensor,
        *,
        learn_guided: bool,
        reward_guided: bool,
        blind_move: torch.Tensor | None = None,
        hold_action: torch.Tensor | None = None,
        ahead_guard: bool = False,
    ) -> AgentTables | None:
        fast = self._fast_encoder()
        if fast is None:
            return None
        table, m_sensors, m_prev, m_ahead = fast
        none = torch.zeros(0, dtype=torch.int64)
        return AgentTables(
            state_table=_numpy(table),
            sensor_mul=int(m_sensors),
            prev_mul=int(m_prev),
            ahead_mul=int(m_ahead),
            guide_key=_numpy(guide_key),
            guide_mul=int(guide_mul),
            guide_lut=_numpy(guide_lut),
            blind_move=_numpy(none if blind_move is None else blind_move),
            hold_action=_numpy(none if hold_action is None else hold_action),
            learn_guided=bool(learn_guided),
            reward_guided=bool(reward_guided),
            ahead_radix=self._ahead_radix() if ahead_guard and m_ahead else 0,
        )

    def _ahead_radix(self) -> int:
        enc = self.encoder
        return int(enc.radices[enc.features.index("mover_ahead")])

    def _fast_encoder(self) -> tuple[torch.Tensor, int, int, int] | None:
        """(table, sensors, prev_sensors and mover_ahead multipliers), built once per
        encoder."""
        enc = self.encoder
        cached = self.__dict__.get("_fast_enc")
        if cached is not None and cached[0] is enc:
            return cached[1]
        fast = None
        if type(enc) is StateEncoder:
            fast = _state_table(self.world, enc, self.key_features())
        self._fast_enc = (enc, fast)
        return fast

    def act(
        self,
        obs: Observation,
        states: torch.Tensor,
        epsilon: float,
        rng: MTState,
    ) -> Decision:
        actions = self.table.epsilon_greedy(states, epsilon, rng)
        no = torch.zeros_like(actions, dtype=torch.bool)
        return Decision(actions, no, ~no, no)


class HybridAgent(Agent):
    """A*-guided Q-learning (report Part 2, Algorithm 3).

    Near an obstacle (`max(sensors) >= danger_threshold`) it acts epsilon-greedily on the table;
    elsewhere it follows the direction field (on the path: toward the next node; off it: the
    free-space rule baked into the field). Guided ticks do not learn unless `learn_guided`.
    Cells where the field has no heading (cut off from the path) fall back to the table.
    With `danger_source="movers"` only readings the static map does not explain count.
    """

    name = "hybrid"

    def __init__(self, world: World, encoder: StateEncoder, table: QTable, **kw) -> None:
        super().__init__(world, encoder, table, **kw)
        # Baked guidance. Per key (frame cell, heading): 64 * t + static code, t = 0 where the
        # field has no heading, else 1 + the action toward it. Per (sensor code, that value):
        # the guided action, or -1 where the agent is in danger or has no guidance.
        wanted = world.wanted_heading.long().repeat_interleave(4)
        heading = torch.arange(wanted.numel()) % 4
        if world.actions == "relative5":
            toward = _RELATIVE_TOWARD[(wanted - heading) % 4]
        else:
            toward = _ABSOLUTE_TOWARD[wanted.clamp_min(0)]
        t = torch.where(wanted >= 0, toward + 1, 0)
        if self.blind_moves != "take":
            t = self._guard_blind_moves(world, t, toward, heading)
        # guide_move: the guided move's direction relative to the robot (0 also for none)
        move = torch.as_tensor(action_tables(world.actions, world.turn_moves)[1])
        moved = move[heading, (t - 1).clamp_min(0)]
        self._guide_move = torch.where((t > 0) & (moved >= 0), (moved - heading) % 4, 0)
        # `check`: per (heading, action), whether the action moves into a cell no sensor covers
        # (1) and the action that holds instead while a mover is at or beside that cell
        self._blind_move, self._hold_action = _blind_move_tables(world)
        # key value = (lane bits * 5 + t) * 64 + static code; lane bits (`threats`): where a
        # mover seen by a ray could enter the cell ahead this tick (_threat_bits)
        lanes = _threat_bits(world, heading) if self.danger_source == "threats" else 0 * t
        if self.danger_source == "threats" and world.actions == "relative5":
            # a guided move other than ahead: bit 1 where it enters a lane cell (elsewhere no
            # mover can reach its cell, so the move is never handed to the table)
            target = (torch.arange(t.numel()) // 4 + world.move_offset[heading * 5 + t - 1]).clamp(
                0, world.mover_lanes.numel() - 1
            )
            lanes = torch.where(t > 1, world.mover_lanes[target].long(), lanes)
        self._guide_key = (lanes * _GUIDE_VALUES + t) * SENSOR_CODES + _pack3(world.static_sensors)
        # index = value + span * sensor code (lane bits only matter, and take room, for threats)
        lut = _guide_lut(self.danger_source, world.actions, self.danger_threshold)
        self._guide_mul = lut.numel() // SENSOR_CODES
        self._guide_lut = lut

    def _guard_blind_moves(
        self, world: World, t: torch.Tensor, toward: torch.Tensor, heading: torch.Tensor
    ) -> torch.Tensor:
        """Guide values `t` (per key: 1 + guided action, 0 none) without blind lane entries.

        A guided move into a cell no sensor covers (a turn or a step back; the sensors look
        ahead) that a mover can reach goes to the table (`table`); or (`avoid`), on every
        scenario with movers, each key takes the move of least lane-safe cost to go
        (`planning.lane_safe`), keeping the field's own move where it is among the best (so
        the guidance is one consistent policy, with no loops between replaced and kept moves).
        """
        new_heading, move = action_tables(world.actions, world.turn_moves)
        move_t = torch.as_tensor(move)
        step = [dr * world.frame_width + dc for dr, dc in HEADING_DELTAS]
        at = torch.arange(t.numel()) // 4  # the key's frame index
        lanes = world.mover_lanes
        m = move_t[heading, toward.clamp_min(0)]
        target = (at + torch.tensor(step)[m.clamp_min(0)]).clamp(0, lanes.numel() - 1)
        risky = (t > 0) & (m >= 0) & (m != heading) & lanes[target]
        if self.blind_moves == "table":
            return torch.where(risky, 0, t)  # `avoid` and `check` plan around them
        t = t.clone()
        F, Hf, Wf = world.frame_size, world.frame_height, world.frame_width
        for s, scen in enumerate(world.scenarios):
            if not scen.movers:
                continue
            lane_grid = lanes[s * F : (s + 1) * F].view(Hf, Wf)
            lane_grid = lane_grid[PAD : PAD + scen.height, PAD : PAD + scen.width].numpy()
            penalty = blind_entry_penalty(scen.height, scen.width, self.blind_moves)
            axes = world.lane_axes[s * F : (s + 1) * F].view(Hf, Wf)
            axes = axes[PAD : PAD + scen.height, PAD : PAD + scen.width].numpy()
            cost = lane_safe_costs(
                scen.blocked,
                scen.goal,
                lane_grid,
                new_heading,
                move,
                penalty,
                axes,
                ALONG_LANE_COST,
            )
            _least_cost_moves(
                t.numpy(), scen, s * F, Wf, lanes.numpy(), cost, penalty, new_heading, move,
                world.num_actions,
            )  # fmt: skip
        return t

    def _hold_blind_moves(self, obs: Observation, actions: torch.Tensor) -> torch.Tensor:
        """`check`, a shield on every action (guided or the table's): a move into a mover's
        lane cell that no sensor covers while a mover stands on that cell or next to it (so
        it may enter it this tick) is replaced by the first of (the hold action, then the
        actions in order) whose cell is free and not such a threatened lane cell (the robot's
        own cell for wait). A proximity check of the blind cell; where no action passes it, the
        first whose cell no mover can meet this tick (the cells each may take next, as its kind
        declares them, and swaps); where none, the action stays. A move into a known wall or
        obstacle (the map is known: the sensors do not cover the robot's sides) is replaced the
        same way."""
        world = self.world
        A = world.num_actions
        ha = obs.heading * A + actions
        blind = self._blind_move.index_select(0, ha) > 0
        offset, lanes = world.frame_offset, world.mover_lanes
        into_wall = world.blocked.index_select(0, offset + obs.cell + world.move_offset[ha])
        if not bool(into_wall.any()) and (world.num_movers == 0 or not bool(blind.any())):
            return actions
        cells = world.mover_cells(world.state)  # [B, M]
        wf = world.frame_width

        def threatened(ha: torch.Tensor) -> torch.Tensor:
            cell = obs.cell + world.move_offset.index_select(0, ha)
            dr = (cells // wf - (cell // wf).unsqueeze(1)).abs()
            dc = (cells % wf - (cell % wf).unsqueeze(1)).abs()
            beside = ((dr + dc <= 1) & (cells >= 0)).any(1)
            return lanes.index_select(0, offset + cell) & beside, cell

        hit, _ = threatened(ha)
        todo = (blind & hit) | into_wall
        if not bool(todo.any()):
            return actions
        out = actions.clone()
        for k in range(-1, A):  # -1: the hold action
            cand = self._hold_action.index_select(0, ha) if k < 0 else torch.full_like(ha, k)
            cand_ha = obs.heading * A + cand
            hit, cell = threatened(cand_ha)
            ok = ~hit & ~world.blocked.index_select(0, offset + cell)
            out = torch.where(todo & ok, cand, out)
            todo &= ~ok
        if bool(todo.any()):  # nowhere clear: the first move no mover can meet this tick
            envs = todo.nonzero().squeeze(1)
            st, robot = world.state, obs.cell.index_select(0, envs)
            movers = (t.contiguous().numpy() for t in (st.mover_at, st.mover_dir, st.mover_wait))
            at, direction, wait = movers
            meets = torch.empty(envs.shape[0], dtype=torch.bool)
            for k in range(-1, A):
                cand = self._hold_action.index_select(0, ha) if k < 0 else torch.full_like(ha, k)
                cell = obs.cell + world.move_offset.index_select(0, obs.heading * A + cand)
                target = cell.index_select(0, envs)
                movers_may_meet(
                    world.tables, envs.numpy(), robot.numpy(), target.numpy(), at, direction,
                    wait, meets.numpy(),
                )  # fmt: skip
                ok = ~meets & ~world.blocked.index_select(0, offset.index_select(0, envs) + target)
                ok_all = torch.zeros_like(todo).index_copy_(0, envs, ok)
                out = torch.where(todo & ok_all, cand, out)
                todo &= ~ok_all
        return out

    def key_features(self) -> dict[str, torch.Tensor]:
        return {"guide_move": self._guide_move}

    def kernel_tables(self) -> AgentTables | None:
        if type(self) is not HybridAgent:
            return None
        check = self.blind_moves == "check"
        return self._kernel_tables(
            self._guide_key, self._guide_mul, self._guide_lut,
            learn_guided=self.learn_guided, reward_guided=True,
            blind_move=self._blind_move if check else None,
            hold_action=self._hold_action if check else None,
            ahead_guard=self._ahead_guard,
        )  # fmt: skip

    @property
    def _ahead_guard(self) -> bool:
        """A guided step forward is in danger where the prediction says it collides or may
        (`mover_ahead` 1 or 3): with the threats rule and the prediction in the state."""
        return (
            self.danger_source == "threats"
            and self.world.actions == "relative5"
            and "mover_ahead" in self.encoder.features
        )

    def act(self, obs, states, epsilon, rng) -> Decision:
        greedy = self.table.epsilon_greedy(states, epsilon, rng)
        key, code, _ = self.world.obs_codes(obs)
        value = self._guide_key.index_select(0, key).add_(code, alpha=self._guide_mul)
        guide = self._guide_lut.index_select(0, value)
        guided = guide >= 0
        if self._ahead_guard and obs.mover_ahead is not None:
            ahead = obs.mover_ahead
            guided &= (guide != 0) | ((ahead != 1) & (ahead != 3))
        actions = torch.where(guided, guide, greedy)
        if self.blind_moves == "check":
            actions = self._hold_blind_moves(obs, actions)
        learn = torch.ones_like(guided) if self.learn_guided else ~guided
        return Decision(actions, guided, learn, guided)


class RegionsAgent(Agent):
    """Region-directed Q-learning in the corridor (report Part 1, Algorithm 2).

    If any sensor reads `danger_threshold` (2) or more it acts epsilon-greedily on the table,
    otherwise it takes its region's action (cells outside every region use the table). Every
    tick updates the table.
    """

    name = "regions"

    def __init__(self, world: World, encoder: StateEncoder, table: QTable, **kw) -> None:
        super().__init__(world, encoder, table, **kw)
        if world.actions != "absolute6":
            raise ValueError("the regions agent needs agent.actions=absolute6 (up/down/left/right)")
        grids = []
        for s in world.scenarios:
            grid = np.full(s.shape, -1, dtype=np.int64)
            for region in reversed(s.regions):  # the first listed region wins on overlaps
                r0, r1 = region.rows
                c0, c1 = region.cols
                grid[r0 : r1 + 1, c0 : c1 + 1] = ACTION_NAMES_ABSOLUTE.index(region.action)
            grid[s.blocked] = -1
            grids.append(grid)
        self.region_action = world.frame(grids, fill=-1)
        # Baked: per key (frame cell, heading) the region action + 1 (0: none); per (sensor
        # code, that value) the region action, or -1 in danger or outside every region.
        self._region_key = (self.region_action + 1).repeat_interleave(4)
        # index = value + _REGION_VALUES * code
        code = torch.arange(SENSOR_CODES).repeat_interleave(_REGION_VALUES)
        value = torch.arange(_REGION_VALUES).repeat(SENSOR_CODES)
        danger = _unpack3(code).amax(1) >= self.danger_threshold
        self._region_lut = torch.where(~danger & (value > 0), value - 1, -1)

    def kernel_tables(self) -> AgentTables | None:
        if type(self) is not RegionsAgent:
            return None
        # Algorithm 2 learns on region ticks too
        return self._kernel_tables(
            self._region_key, _REGION_VALUES, self._region_lut, learn_guided=True,
            reward_guided=False,
        )  # fmt: skip

    def act(self, obs, states, epsilon, rng) -> Decision:
        greedy = self.table.epsilon_greedy(states, epsilon, rng)
        key, code, _ = self.world.obs_codes(obs)
        region = self._region_lut.index_select(
            0, self._region_key.index_select(0, key).add_(code, alpha=_REGION_VALUES)
        )
        guided = region >= 0
        actions = torch.where(guided, region, greedy)
        # Algorithm 2 observes the real reward on region ticks too.
        return Decision(actions, guided, torch.ones_like(guided), torch.zeros_like(guided))


@functools.cache
def _guide_lut(danger_source: str, actions: str, danger_threshold: int) -> torch.Tensor:
    """The hybrid agent's guided action per (sensor code, key value), -1 where the agent is in
    danger or has no guidance (index = value + span * code, span = the key values). It does not
    depend on the map, so it is made once per process (a build made it in 0.1-0.5 s), and over
    [codes, values] by broadcasting: no division of the 393k indices. Read only."""
    lane_values = 16 if danger_source == "threats" else 1
    span = lane_values * _GUIDE_VALUES * SENSOR_CODES
    readings = _unpack3(torch.arange(SENSOR_CODES))[:, None, :]  # [code, 1, ray]
    value = torch.arange(span)
    static = _unpack3(value % SENSOR_CODES)[None, :, :]  # [1, value, ray]
    guided_action = (value // SENSOR_CODES % _GUIDE_VALUES - 1)[None, :]
    if danger_source in ("movers", "threats"):
        readings = torch.where(readings > static, readings, 0)
    danger = readings.amax(2) >= danger_threshold  # [code, value]
    if danger_source == "threats" and actions == "relative5":
        # a guided step ahead is in danger only where a seen mover can enter its cell this
        # tick: on it while it may step toward the robot, one beyond on a lane along the
        # heading, or beside it on a lane across the heading
        bits = (value // (_GUIDE_VALUES * SENSOR_CODES))[None, :]
        threat = (
            ((readings[..., 0] == 3) & (bits & 1 > 0))
            | ((readings[..., 0] == 2) & (bits & 2 > 0))
            | ((readings[..., 1] == 3) & (bits & 4 > 0))
            | ((readings[..., 2] == 3) & (bits & 8 > 0))
        )
        danger = torch.where(
            guided_action == 0, threat, danger & ((guided_action < 0) | (bits & 1 > 0))
        )
    return torch.where(~danger & (guided_action >= 0), guided_action, -1).reshape(-1)


def _threat_bits(world: World, heading: torch.Tensor) -> torch.Tensor:
    """Per key (frame cell, heading), 4 bits: where a mover that a ray sees could enter the
    cell ahead (X) this tick, by the lanes' axes: 1 on X itself, on a lane along the heading
    (it may step toward the robot; a one-cell patrol counts as both axes); 2 one beyond X, on a
    lane along the heading; 4 and 8 beside X (the forward-left and forward-right diagonal
    cells), on a lane across the heading."""
    axes = world.lane_axes
    size = axes.numel()
    step = torch.tensor([dr * world.frame_width + dc for dr, dc in HEADING_DELTAS])
    at = torch.arange(heading.numel()) // 4
    ahead = at + step[heading]
    along = torch.where(heading % 2 == 0, 1, 2)  # east/west: a horizontal lane runs along

    def lane(cell: torch.Tensor, bit: torch.Tensor) -> torch.Tensor:
        return (axes[cell.clamp(0, size - 1)] & bit) > 0

    return (
        lane(ahead, along).long()
        | lane(ahead + step[heading], along).long() * 2
        | lane(ahead + step[(heading + 1) % 4], 3 - along).long() * 4
        | lane(ahead + step[(heading + 3) % 4], 3 - along).long() * 8
    )


def _least_cost_moves(
    t: np.ndarray,
    scen: Scenario,
    base: int,
    Wf: int,
    lanes: np.ndarray,
    cost: np.ndarray,
    penalty: float,
    new_heading: np.ndarray,
    move: np.ndarray,
    num_actions: int,
) -> None:
    """`blind_moves` `avoid` / `check` planning of one scenario, in place on the guide values
    `t` (1 + action, 0 none; keys `(frame index) * 4 + heading` from `base`): per free cell
    and heading, the move of least 1 + blind-entry penalty + lane-safe cost to go of the cell
    it leads to (ties: a forward move, then the lower action), unless the key's own move is
    among the best; no finite cost: no guidance. Keys without a move into a free in-grid cell
    stay as they are. Arrays over (cell, heading, action): a plain loop over them took 28.6 s
    for the 512 generated worlds here, this 1.1-1.3 s."""
    A = num_actions
    rows, cols = np.nonzero(~scen.blocked)
    mh = move[:4, :A]  # [4, A] the move's direction, -1 none
    delta = np.asarray(HEADING_DELTAS)[np.clip(mh, 0, 3)]  # [4, A, 2] the move's (dr, dc)
    dr, dc = delta[..., 0], delta[..., 1]
    nr, nc = rows[:, None, None] + dr, cols[:, None, None] + dc  # [n, 4, A]
    valid = (mh >= 0) & (nr >= 0) & (nr < scen.height) & (nc >= 0) & (nc < scen.width)
    nr, nc = np.clip(nr, 0, scen.height - 1), np.clip(nc, 0, scen.width - 1)
    valid &= ~scen.blocked[nr, nc]
    fi = base + (rows + PAD) * Wf + cols + PAD  # [n] frame index of each free cell
    turned = mh != np.arange(4)[:, None]  # [4, A] not a move ahead: no sensor covers it
    blind = turned & lanes[fi[:, None, None] + dr * Wf + dc]
    total = (1.0 + np.where(blind, penalty, 0.0)) + cost[nr, nc, new_heading[:4, :A]]
    total = np.where(valid, total, np.inf)
    best = total.min(axis=2)  # [n, 4]
    ties = valid & (total == best[..., None])
    best_action = np.where(ties, turned * A + np.arange(A), 2 * A).argmin(axis=2)
    keys = fi[:, None] * 4 + np.arange(4)  # [n, 4]
    own = t[keys] - 1
    pick = np.clip(own, 0, A - 1)[..., None]
    own_best = (
        (own >= 0)
        & np.take_along_axis(valid, pick, axis=2)[..., 0]
        & (np.take_along_axis(total, pick, axis=2)[..., 0] == best)
    )
    change = valid.any(axis=2) & ~own_best
    t[keys[change]] = np.where(np.isfinite(best), best_action + 1, 0)[change]


def _blind_move_tables(world: World) -> tuple[torch.Tensor, torch.Tensor]:
    """int64 `[4 * A]` per (heading, action): 1 where the action moves into a cell no sensor
    covers (a move other than straight ahead), and the hold action that replaces it while a
    mover is near that cell: wait, or with in-place turns only (absolute6) the turn toward it
    (rotate, then the move is seen)."""
    _, move = action_tables(world.actions, world.turn_moves)
    heading = np.arange(4)[:, None]
    blind = (move >= 0) & (move != heading)
    names = world.action_names
    if "wait" in names:
        hold = np.full(move.shape, names.index("wait"))
    else:  # toward the cell: right when it lies to the right, else left (also when behind)
        right = (move - heading) % 4 == 3
        hold = np.where(right, names.index("turn_right"), names.index("turn_left"))
    return torch.as_tensor(blind.astype(np.int64).reshape(-1)), torch.as_tensor(hold.reshape(-1))


def _pack3(readings: torch.Tensor) -> torch.Tensor:
    return readings[:, 0] * 16 + readings[:, 1] * 4 + readings[:, 2]


def _unpack3(code: torch.Tensor) -> torch.Tensor:
    return torch.stack((code // 16, code // 4 % 4, code % 4), dim=1)


def _state_table(
    world: World, encoder: StateEncoder, own: dict[str, torch.Tensor]
) -> tuple[torch.Tensor, int, int, int] | None:
    """Bake an encoder for the world: `encode(obs) = table[key] + ms * sensors + mp * prev +
    ma * mover_ahead`; `own` holds the agent's own per-key features (`key_features`).

    `table[key]` (key = frame offset * 4 + cell * 4 + heading, all frame cells and headings) is
    the sum over the cell and heading features of value * multiplier, so the state index is
    exactly `encoder.encode(world.features(obs, encoder.features))`. None when a feature is
    unknown or a multiplier exceeds int64 (the generic path then raises as it would).
    """
    if encoder.num_states - 1 > 2**63 - 1:
        return None
    size = len(world.scenarios) * world.frame_size  # every frame cell of every scenario...
    at = torch.arange(size).repeat_interleave(4)
    heading = torch.arange(4).repeat(size)  # ...in every heading: the key order
    none = torch.zeros(size * 4, 3, dtype=torch.int64)
    obs = Observation(at % world.frame_size, heading, none, none)
    per_tick = ("sensors", "prev_sensors", "mover_ahead")
    cell_features = [f for f in encoder.features if f not in per_tick and f not in own]
    try:
        values = world.features_at(at, obs, cell_features)
    except KeyError:
        return None
    values.update(own)
    table = torch.zeros(size * 4, dtype=torch.int64)
    m_sensors = m_prev = m_ahead = 0
    for f, m in zip(encoder.features, encoder.multipliers, strict=True):
        if f == "sensors":
            m_sensors = m
        elif f == "prev_sensors":
            m_prev = m
        elif f == "mover_ahead":
            m_ahead = m
        else:
            table += values[f].long() * m
    return table, m_sensors, m_prev, m_ahead


def make_agent(name: str, world: World, encoder: StateEncoder, table: QTable, **kw) -> Agent:
    classes = {"q": Agent, "hybrid": HybridAgent, "regions": RegionsAgent}
    if name not in classes:
        raise ValueError(f"unknown agent {name!r} (choose from {', '.join(AGENTS)})")
    agent = classes[name](world, encoder, table, **kw)
    if "guide_move" in encoder.features and "guide_move" not in agent.key_features():
        raise ValueError(
            f"state feature 'guide_move' is the hybrid's guidance; agent {name!r} has none"
        )
    if "mover_ahead" in encoder.features and not world.predict_ahead:
        raise ValueError("state feature 'mover_ahead' needs World(predict_ahead=True)")
    return agent
