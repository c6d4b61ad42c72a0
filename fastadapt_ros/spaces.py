"""Observation and action space descriptions shared by environments, checkpoints and nodes.

A space is described by plain data (kind, element names, bounds) so that it can be stored in
a checkpoint's JSON header, published on ``env_info`` and compared without gymnasium.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class SpaceSpec:
    """A box of named real elements, or a discrete choice among named actions.

    For ``kind == "box"`` there is one name, low and high per element. For
    ``kind == "discrete"`` the names label the choices and the space is one element on the wire
    (the index of the choice).
    """

    kind: str
    names: tuple[str, ...]
    low: tuple[float, ...] = ()
    high: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        if self.kind not in ("box", "discrete"):
            raise ValueError(f"space kind must be 'box' or 'discrete', got {self.kind!r}")
        if len(set(self.names)) != len(self.names):
            raise ValueError(f"space element names are not unique: {self.names}")
        if self.kind == "box" and not (len(self.low) == len(self.high) == len(self.names)):
            raise ValueError("a box space needs one low and one high bound per named element")

    @classmethod
    def box(cls, names, low, high) -> "SpaceSpec":
        names = tuple(names)
        low = np.broadcast_to(np.asarray(low, dtype=float), (len(names),))
        high = np.broadcast_to(np.asarray(high, dtype=float), (len(names),))
        return cls("box", names, tuple(low.tolist()), tuple(high.tolist()))

    @classmethod
    def discrete(cls, names) -> "SpaceSpec":
        return cls("discrete", tuple(names))

    @property
    def is_discrete(self) -> bool:
        return self.kind == "discrete"

    @property
    def size(self) -> int:
        """Number of float elements this space takes in a message."""
        return 1 if self.is_discrete else len(self.names)

    @property
    def n(self) -> int:
        """Number of choices of a discrete space."""
        if not self.is_discrete:
            raise AttributeError("only a discrete space has a number of choices")
        return len(self.names)

    @property
    def network_size(self) -> int:
        """Width of this space as a network input (one-hot for discrete)."""
        return len(self.names)

    def mismatches(self, other: "SpaceSpec", what: str) -> list[str]:
        """Reasons why ``other`` cannot stand in for this space (empty when it fits)."""
        if self.kind != other.kind:
            return [f"{what} space is {other.kind}, expected {self.kind}"]
        reasons = []
        if self.names != other.names:
            reasons.append(describe_name_difference(self.names, other.names, what))
        if not self.is_discrete and reasons == [] and (
            not np.allclose(self.low, other.low) or not np.allclose(self.high, other.high)
        ):
            reasons.append(f"{what} bounds differ")
        return reasons

    def to_dict(self) -> dict[str, Any]:
        data: dict[str, Any] = {"kind": self.kind, "names": list(self.names)}
        if not self.is_discrete:
            # JSON has no infinity: unbounded elements are stored as null.
            data["low"] = [None if np.isinf(v) else v for v in self.low]
            data["high"] = [None if np.isinf(v) else v for v in self.high]
        return data

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "SpaceSpec":
        if data["kind"] == "discrete":
            return cls.discrete(data["names"])
        low = [-np.inf if v is None else float(v) for v in data["low"]]
        high = [np.inf if v is None else float(v) for v in data["high"]]
        return cls.box(data["names"], low, high)


def describe_name_difference(expected, got, what: str) -> str:
    """A short account of how two element name lists differ (they can be 100 names long)."""
    expected, got = tuple(expected), tuple(got)
    first = next((i for i, (a, b) in enumerate(zip(expected, got)) if a != b), min(len(expected), len(got)))
    shown = lambda names: repr(names[first]) if first < len(names) else "nothing"  # noqa: E731
    return (f"{what} element names differ: expected {len(expected)}, got {len(got)}; "
            f"first difference at element {first}: expected {shown(expected)}, got {shown(got)}")
