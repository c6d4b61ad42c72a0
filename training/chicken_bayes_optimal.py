"""The exact Bayes-optimal return of the Game of Chicken over T4T-1/2/3, and its strategy.

    python -m training.chicken_bayes_optimal [--rounds 13]

The other driver is deterministic given its type k, so what the agent knows before a round is
the set of types its moves so far are consistent with (the prior is uniform), and what matters
of the past for the future is how many rounds in a row the agent has just swerved. Dynamic
programming over (round, swerves in a row, consistent types) is exact: each of the agent's two
moves splits the consistent types by the move the other makes; the value averages over the
split with the prior's weights. The program prints the value and, for each type, the moves the
Bayes-optimal agent makes against it (ties go to swerving).
"""
from __future__ import annotations

import argparse
from functools import lru_cache

from sim_bridge.game_of_chicken import ACTION_NAMES, PARTNER_TYPES, PAYOFF, ROUNDS, SWERVE, STRAIGHT, tit_for_tat


def bayes_optimal(rounds: int = ROUNDS, types: tuple[int, ...] = PARTNER_TYPES):
    """(value, policy): the Bayes-optimal expected return under a uniform prior over ``types``, and
    its move for (round, swerves in a row, consistent types)."""

    @lru_cache(maxsize=None)
    def value_and_move(t: int, run: int, consistent: frozenset) -> tuple[float, int]:
        if t == rounds:
            return 0.0, SWERVE
        best = None
        for move in (SWERVE, STRAIGHT):
            next_run = run + 1 if move == SWERVE else 0
            total = 0.0
            for other in (SWERVE, STRAIGHT):
                group = frozenset(k for k in consistent if tit_for_tat(k, run) == other)
                if group:
                    total += len(group) / len(consistent) * (
                        PAYOFF[move][other] + value_and_move(t + 1, next_run, group)[0])
            if best is None or total > best[0] + 1e-12:
                best = (total, move)
        return best

    return value_and_move(0, 0, frozenset(types))[0], (lambda t, run, consistent: value_and_move(t, run, consistent)[1])


def play(policy, k: int, rounds: int = ROUNDS, types: tuple[int, ...] = PARTNER_TYPES) -> tuple[list[int], float]:
    """The moves ``policy`` makes against T4T-k and the return it earns."""
    run, consistent, moves, total = 0, frozenset(types), [], 0.0
    for t in range(rounds):
        move = policy(t, run, consistent)
        other = tit_for_tat(k, run)
        total += PAYOFF[move][other]
        consistent = frozenset(j for j in consistent if tit_for_tat(j, run) == other)
        run = run + 1 if move == SWERVE else 0
        moves.append(move)
    return moves, total


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="python -m training.chicken_bayes_optimal",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=ROUNDS)
    args = parser.parse_args(argv)
    if args.rounds < 1:
        parser.error("--rounds must be at least 1")
    value, policy = bayes_optimal(args.rounds)
    print(f"Bayes-optimal return over {args.rounds} rounds, T4T-1/2/3 equally likely: {value:.4f}")
    for k in PARTNER_TYPES:
        moves, total = play(policy, k, args.rounds)
        print(f"  T4T-{k}: {total:6.2f}  " + " ".join(ACTION_NAMES[m][:2] for m in moves))


if __name__ == "__main__":
    main()
