"""The Treasure Hunt of thesis section 7.4.2 and appendix C.2: two agents bank coloured coins.

A 10 x 10 grid of cells (x, y), (0, 0) at the bottom left, with a red and a blue bank and coins of
both colours. The agent plays with one hard-coded partner, the task: one that collects only red
coins, one only blue, or one that alternates, starting with red. Either agent picks up a coin by
stepping onto it empty-handed (+0.1) and drops it by stepping onto a bank (+1 at the bank of its
colour, -1 at the other); a dropped coin comes back at a random free cell. An agent that would
walk off the grid or into the other agent stays where it is, and the two colliding costs 0.1.
The game is collaborative: the reward, the two agents' together, is each one's. 100 steps an episode.

A partner goes straight for the nearest coin of the colour it prefers, along the longer axis
first, without avoiding the other agent or other coins; with a coin in hand (also one of the
wrong colour it walked over) it goes to that coin's bank. With no coin of its colour on the grid,
it waits. The agent does best to learn which colour that is and take the others.

Where the thesis is silent, chosen here:
- one coin of each colour, so that a partner waits while the agent holds the coin it wants (the
  thesis's partners wait when none is left); the red bank at (0, 9) (top left), the blue one at
  (9, 9) (top right); the agent starts at (0, 0), the partner at (9, 0); coins start at random
  free cells;
- both move at once; a move is blocked by the other agent's cell as it was before the step, and
  the two never enter one cell (both stay, a collision); a move onto a bank or a coin is allowed;
- the observation: both agents' cells, what each carries (one-hot: nothing, red, blue), each
  coin's cell and whether it lies on the grid (red first; a carried coin's cell is the
  carrier's), all scaled to [0, 1], and the fraction of the episode played.
"""
from __future__ import annotations

import gymnasium as gym
import numpy as np

from fastadapt_ros.spaces import SpaceSpec
from sim_bridge.task_env import TaskEnv

SIZE = 10
ACTION_NAMES = ("noop", "left", "right", "up", "down")
MOVES = ((0, 0), (-1, 0), (1, 0), (0, 1), (0, -1))
RED, BLUE = 0, 1
COLOURS = ("red", "blue")
COINS_PER_COLOUR = 1
BANKS = ((0, SIZE - 1), (SIZE - 1, SIZE - 1))  # by colour
AGENT_START, PARTNER_START = (0, 0), (SIZE - 1, 0)
PARTNER_TYPES = ("red", "blue", "alternating")
PICK_UP, RIGHT_BANK, WRONG_BANK, COLLISION = 0.1, 1.0, -1.0, -0.1
HORIZON = 100
NOTHING = -1


def hard_coded_move(cell, held_colour: int | None, wanted_colour: int, coins) -> int:
    """A hard-coded partner's move from ``cell``: with a coin of ``held_colour`` in hand, towards its
    bank; else towards the nearest of ``coins`` ((colour, cell) on the grid) of ``wanted_colour``;
    with none of those, no-op."""
    if held_colour is not None:
        return _step_towards(cell, BANKS[held_colour])
    wanted = [c for colour, c in coins if colour == wanted_colour]
    if not wanted:
        return 0
    return _step_towards(cell, min(wanted, key=lambda c: abs(c[0] - cell[0]) + abs(c[1] - cell[1])))


def _step_towards(position, target) -> int:
    """The move that closes the longer of the two distances to ``target`` (x on ties); no-op there."""
    dx, dy = target[0] - position[0], target[1] - position[1]
    if dx == dy == 0:
        return 0
    if abs(dx) >= abs(dy):
        return 2 if dx > 0 else 1
    return 3 if dy > 0 else 4


class TreasureHunt(TaskEnv):
    env_id = "TreasureHunt"
    dt = 1.0
    horizon = HORIZON
    default_episodes_per_task = 1
    task_names = ("partner_type",)
    other_agent_actions = len(ACTION_NAMES)

    def __init__(self):
        self.observation_space = gym.spaces.Box(0.0, 1.0, shape=(len(self.observation_names()),), dtype=np.float32)
        self.action_space = gym.spaces.Discrete(len(ACTION_NAMES))
        self._type = 0
        self._reset_state()

    @staticmethod
    def observation_names() -> tuple[str, ...]:
        names = []
        for who in ("agent", "partner"):
            names += [f"{who}_x", f"{who}_y", f"{who}_carries_nothing", f"{who}_carries_red", f"{who}_carries_blue"]
        for colour in COLOURS:
            for i in range(COINS_PER_COLOUR):
                names += [f"{colour}_coin_{i}_x", f"{colour}_coin_{i}_y", f"{colour}_coin_{i}_on_grid"]
        return (*names, "time")

    @property
    def observation_spec(self) -> SpaceSpec:
        return SpaceSpec.box(self.observation_names(), 0.0, 1.0)

    @property
    def action_spec(self) -> SpaceSpec:
        return SpaceSpec.discrete(ACTION_NAMES)

    def sample_task(self, rng: np.random.Generator) -> np.ndarray:
        return np.array([float(rng.integers(len(PARTNER_TYPES)))])

    def set_task(self, task, check_support: bool = True) -> None:
        task = self._check_task(task, 1)
        if task[0] not in range(len(PARTNER_TYPES)):
            raise ValueError(f"TreasureHunt's partner is 0 (red), 1 (blue) or 2 (alternating), got {task[0]}")
        self._type = int(task[0])

    def get_task(self) -> np.ndarray:
        return np.array([float(self._type)])

    def _reset_state(self) -> None:
        self._cells = [AGENT_START, PARTNER_START]
        self._carrying = [NOTHING, NOTHING]  # the index of the coin each carries
        self._coins: list[tuple[int, int] | None] = [None] * (2 * COINS_PER_COLOUR)  # None: carried
        self._wanted = {kind: RED if kind != "blue" else BLUE for kind in PARTNER_TYPES}  # each type's next colour
        self._consistent = set(range(len(PARTNER_TYPES)))
        self._t = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._reset_state()
        for coin in range(len(self._coins)):
            self._coins[coin] = self._free_cell()
        return self._observation(), {}

    @staticmethod
    def colour(coin: int) -> int:
        return coin // COINS_PER_COLOUR

    def _free_cell(self) -> tuple[int, int]:
        taken = {*self._cells, *BANKS, *(c for c in self._coins if c is not None)}
        free = [(x, y) for x in range(SIZE) for y in range(SIZE) if (x, y) not in taken]
        return free[self.np_random.integers(len(free))]

    def partner_move(self, kind: str) -> int:
        """The move a partner of type ``kind`` makes now."""
        held = self._carrying[1]
        coins = [(self.colour(i), c) for i, c in enumerate(self._coins) if c is not None]
        return hard_coded_move(self._cells[1], None if held == NOTHING else self.colour(held), self._wanted[kind],
                               coins)

    def step(self, action, other_action: int | None = None):
        action = int(action)
        if action not in range(len(ACTION_NAMES)):
            raise ValueError(f"TreasureHunt action must be 0-4 {ACTION_NAMES}, got {action}")
        moves = [self.partner_move(kind) for kind in PARTNER_TYPES]
        other = moves[self._type] if other_action is None else self._check_other_action(other_action)
        self._consistent = {k for k in self._consistent if moves[k] == other}
        reward = self._move((action, other))
        for who in (0, 1):
            reward += self._pick_up_or_drop(who)
        self._t += 1
        return self._observation(), reward, False, False, {"other_action": other, "other_reward": reward}

    def other_observation(self) -> np.ndarray:
        obs = self._observation()
        return np.concatenate((obs[5:10], obs[:5], obs[10:]))

    def _move(self, actions) -> float:
        targets = []
        for cell, action in zip(self._cells, actions):
            x, y = cell[0] + MOVES[action][0], cell[1] + MOVES[action][1]
            targets.append((x, y) if 0 <= x < SIZE and 0 <= y < SIZE else cell)
        if targets[0] == targets[1] and any(t != c for t, c in zip(targets, self._cells)):
            return COLLISION  # both stay
        blocked = [targets[i] != self._cells[i] and targets[i] == self._cells[1 - i] for i in (0, 1)]
        self._cells = [cell if stop else target for cell, target, stop in zip(self._cells, targets, blocked)]
        return COLLISION if any(blocked) else 0.0

    def _pick_up_or_drop(self, who: int) -> float:
        cell, held = self._cells[who], self._carrying[who]
        if held != NOTHING and cell in BANKS:
            self._carrying[who] = NOTHING
            self._coins[held] = self._free_cell()
            if who == 1:  # an alternating partner turns to the other colour once it has banked one
                self._wanted["alternating"] = 1 - self._wanted["alternating"]
            return RIGHT_BANK if BANKS[self.colour(held)] == cell else WRONG_BANK
        if held == NOTHING and cell in self._coins:
            coin = self._coins.index(cell)
            self._coins[coin], self._carrying[who] = None, coin
            return PICK_UP
        return 0.0

    def exact_belief(self) -> np.ndarray:
        """The posterior over the partner's types: uniform over those that would have moved as it did."""
        if not self._consistent:
            raise ValueError(f"the partner ({PARTNER_TYPES[self._type]}) has moved as none of the types would")
        belief = np.array([k in self._consistent for k in range(len(PARTNER_TYPES))], dtype=np.float64)
        return belief / belief.sum()

    def _observation(self) -> np.ndarray:
        scale = 1.0 / (SIZE - 1)
        obs = []
        for who in (0, 1):
            held = self._carrying[who]
            carries = [held == NOTHING, held != NOTHING and self.colour(held) == RED,
                       held != NOTHING and self.colour(held) == BLUE]
            obs += [self._cells[who][0] * scale, self._cells[who][1] * scale, *map(float, carries)]
        for coin, cell in enumerate(self._coins):
            where = cell if cell is not None else self._cells[self._carrying.index(coin)]
            obs += [where[0] * scale, where[1] * scale, float(cell is not None)]
        obs.append(self._t / HORIZON)
        return np.asarray(obs, dtype=np.float32)
