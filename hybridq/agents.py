"""The three policies of SPEC 7: `q`, `hybrid` and `regions`.

Each agent turns an observation into one action per env and says which ticks were guided
(taken from the A* direction field or a region instead of the Q-table) and which ticks update
the table. Epsilon-greedy draws are made for every env on every tick, so the random stream does
not depend on which branch an env took (an independent reference can replay it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from hybridq.encoding import StateEncoder
from hybridq.qtable import QTable
from hybridq.scenario import ACTION_NAMES_ABSOLUTE
from hybridq.world import Observation, World

AGENTS = ("q", "hybrid", "regions")
# relative5 action that moves toward a wanted heading, indexed by (wanted - heading) mod 4:
# ahead -> forward, left -> turn_left, behind -> backward, right -> turn_right.
_RELATIVE_TOWARD = torch.tensor([0, 2, 1, 3])
# absolute6 action moving along an absolute heading: east right, north up, west left, south down.
_ABSOLUTE_TOWARD = torch.tensor([3, 0, 2, 1])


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
    ) -> None:
        self.world = world
        self.encoder = encoder
        self.table = table
        self.danger_threshold = int(danger_threshold)
        if danger_source not in ("any", "movers"):
            raise ValueError(f"danger_source must be 'any' or 'movers', not {danger_source!r}")
        self.danger_source = danger_source
        self.learn_guided = bool(learn_guided)

    def encode(self, obs: Observation) -> torch.Tensor:
        return self.encoder.encode(self.world.features(obs, self.encoder.features))

    def act(
        self,
        obs: Observation,
        states: torch.Tensor,
        epsilon: float,
        generator: torch.Generator,
    ) -> Decision:
        actions = self.table.epsilon_greedy(states, epsilon, generator)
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

    def act(self, obs, states, epsilon, generator) -> Decision:
        greedy = self.table.epsilon_greedy(states, epsilon, generator)
        world = self.world
        wanted = world.wanted_heading[world.frame_offset + obs.cell].long()
        readings = obs.sensors if self.danger_source == "any" else world.mover_danger(obs)
        danger = readings.amax(1) >= self.danger_threshold
        guided = ~danger & (wanted >= 0)
        if world.actions == "relative5":
            toward = _RELATIVE_TOWARD[(wanted - obs.heading) % 4]
        else:
            toward = _ABSOLUTE_TOWARD[wanted.clamp_min(0)]
        actions = torch.where(guided, toward, greedy)
        learn = ~guided | self.learn_guided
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

    def act(self, obs, states, epsilon, generator) -> Decision:
        greedy = self.table.epsilon_greedy(states, epsilon, generator)
        region = self.region_action[self.world.frame_offset + obs.cell]
        danger = obs.sensors.amax(1) >= self.danger_threshold
        guided = ~danger & (region >= 0)
        actions = torch.where(guided, region, greedy)
        # Algorithm 2 observes the real reward on region ticks too.
        return Decision(actions, guided, torch.ones_like(guided), torch.zeros_like(guided))


def make_agent(name: str, world: World, encoder: StateEncoder, table: QTable, **kw) -> Agent:
    classes = {"q": Agent, "hybrid": HybridAgent, "regions": RegionsAgent}
    if name not in classes:
        raise ValueError(f"unknown agent {name!r} (choose from {', '.join(AGENTS)})")
    return classes[name](world, encoder, table, **kw)
