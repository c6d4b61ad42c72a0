"""The hard-coded other agents of the multi-agent task distributions, as agents of their own.

Each plays from its own view of the game (``TaskEnv.other_observation``: the agent's observation
with the two swapped) and remembers what it needs from one observation to the next, so that a
partner node beside the sim moves exactly as the env's built-in partner of that type would.
``PartnerFollower`` answers a stream of transitions with it, once per step.
"""
from __future__ import annotations

import numpy as np

from sim_bridge import game_of_chicken as chicken
from sim_bridge import treasure_hunt as hunt
from fastadapt_ros.wire_format import Transition


class TitForTat:
    """T4T-k of the Game of Chicken: swerves once the other driver has swerved k rounds in a row."""

    def __init__(self, k: int):
        self.k = k
        self.start()

    def start(self) -> None:
        self._run = 0

    def act(self, obs: np.ndarray) -> int:
        if obs[4] > 0:  # a round was played: [own swerved, own straight, other swerved, other straight, rounds]
            self._run = self._run + 1 if obs[2] == 1 else 0
        return chicken.tit_for_tat(self.k, self._run)


class ColourCollector:
    """A Treasure Hunt partner: collects one colour, or alternates between them from red on."""

    def __init__(self, kind: str):
        self.kind = kind
        self.start()

    def start(self) -> None:
        self._wanted, self._held = hunt.RED if self.kind != "blue" else hunt.BLUE, None

    def act(self, obs: np.ndarray) -> int:
        names = hunt.TreasureHunt.observation_names()
        value = dict(zip(names, obs))
        cell = tuple(int(round(value[f"agent_{axis}"] * (hunt.SIZE - 1))) for axis in "xy")
        held = next((c for c, colour in enumerate(hunt.COLOURS) if value[f"agent_carries_{colour}"] == 1), None)
        if self.kind == "alternating" and self._held is not None and held is None:  # it has banked one
            self._wanted = 1 - self._wanted
        self._held = held
        coins = [(c, tuple(int(round(value[f"{colour}_coin_{i}_{axis}"] * (hunt.SIZE - 1))) for axis in "xy"))
                 for c, colour in enumerate(hunt.COLOURS) for i in range(hunt.COINS_PER_COLOUR)
                 if value[f"{colour}_coin_{i}_on_grid"] == 1]
        return hunt.hard_coded_move(cell, held, self._wanted, coins)


#: Strategy names per env, and the partner each makes.
STRATEGIES = {
    "GameOfChicken": {f"t4t-{k}": (lambda k=k: TitForTat(k)) for k in chicken.PARTNER_TYPES},
    "TreasureHunt": {kind: (lambda kind=kind: ColourCollector(kind)) for kind in hunt.PARTNER_TYPES},
}


def make_partner(env_id: str, strategy: str):
    """The partner playing ``strategy`` in ``env_id``; ValueError naming the choices otherwise."""
    if env_id not in STRATEGIES:
        raise ValueError(f"{env_id} has no other agent; partners play in {', '.join(STRATEGIES)}")
    if strategy not in STRATEGIES[env_id]:
        raise ValueError(f"no {env_id} partner {strategy!r}; choose one of {', '.join(STRATEGIES[env_id])}")
    return STRATEGIES[env_id][strategy]()


class PartnerFollower:
    """A partner answering one sim's stream of transitions from its view, step after step: a new
    episode restarts it, and a step sent again (the sim re-sends while it waits) gets the same
    move without moving it on. A step out of order, or another stream's step other than an
    episode start (a new sim taking over), is refused: its memory of the game would not fit."""

    def __init__(self, partner):
        self.partner = partner
        self._last: tuple[int, int, int] | None = None  # (stream, step, move)

    def answer(self, tr: Transition) -> int:
        """The move for ``tr``; ValueError saying why for a step it cannot answer."""
        if self._last is not None:
            stream, step, move = self._last
            if (tr.stream, tr.step) == (stream, step):
                return move
            if tr.stream == stream and tr.step != step + 1:
                raise ValueError(f"step {tr.step} of stream {tr.stream} after step {step}: out of order")
            if tr.stream != stream and not tr.episode_start:
                raise ValueError(f"step {tr.step} of stream {tr.stream}, mid-episode, while following stream {stream}")
        elif not tr.episode_start:
            raise ValueError(f"step {tr.step} of stream {tr.stream} is mid-episode: waiting for an episode start")
        if tr.episode_start:
            self.partner.start()
        move = self.partner.act(np.asarray(tr.obs))
        self._last = (tr.stream, tr.step, move)
        return move
