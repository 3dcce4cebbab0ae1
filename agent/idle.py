"""When a strategy has stopped doing anything useful: back-and-forth moves with nothing tracked.

Late in an episode the learned agent often moves left, right, left, right until the budget
runs out. With nothing tracked a move trains nothing and asks nothing, and a move back returns
to a view whose detections have not changed since the drone left it, so the observations
repeat. The only way out is an ask, and in the 60 simulated test episodes the agent never
asked again after such a stretch (on the field recordings once in 2, without gaining AP;
docs/agent.md, learned behaviour). In simulation these moves cost only budget; in flight they
cost battery. :class:`IdleWatch` recognises the pattern so that the mission runner can end
the orbit early and the evaluation can report how often it happens.

Only moves made while nothing was tracked count: a move with a track trains the detector on
the previous view, so it is work, even if it goes back and forth.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from agent.steps import LEFT, RIGHT, STAY


@dataclass(frozen=True)
class LapGuard:
    """When the learned agent asks although its network would not
    (:class:`agent.agent_policy.AgentPolicy`; why: its module docstring). Unlike the idle
    pattern below, a lap of moves with nothing tracked ends with an ask, not with the orbit."""

    moves: int = 30
    """Moves in a row with nothing tracked after which the guard may ask (0: never, the
    network alone, as in training). One lap of the paper's 30-view orbit: every view seen."""
    confidence: float = 0.0
    """After a box, the guard asks only at a view where the detector's best confidence is below
    this (0: never after a box; 0.5 raised P at drone scale and on seed 1, but on the
    validation sets it cost 29-36% of the ITB for 0.003-0.023 of P). Before any box it asks
    wherever it is."""

    def __post_init__(self) -> None:
        # Named as EvalConfig and the command line name them, so the message points at a flag.
        if self.moves < 0:
            raise ValueError(f"lap_moves must be >= 0, got {self.moves}")
        if not 0.0 <= self.confidence <= 1.0:
            raise ValueError(f"lap_confidence must be in [0, 1], got {self.confidence}")


@dataclass(frozen=True)
class IdleConfig:
    """What counts as idle."""

    moves: int = 4
    """Moves in a row, each with nothing tracked and each the reverse of the one before, after
    which the strategy is idle (0: never). On the shipped agent's 90 validation episodes (seeds
    500, 501 and the hard set 502) it never asked again after 3 such moves, and once after 2;
    4 leaves a margin."""

    def __post_init__(self) -> None:
        if self.moves < 0 or self.moves == 1:
            raise ValueError(
                f"moves must be 0 (never idle) or at least 2 (a move and its reverse), "
                f"got {self.moves}"
            )


class IdleWatch:
    """Fed every action and whether a box was tracked when it was chosen; says when idle."""

    def __init__(self, config: IdleConfig | None = None) -> None:
        self.config = config or IdleConfig()
        self.reset()

    def reset(self) -> None:
        self._run = 0
        self._last: int | None = None

    def update(self, action: int, tracked: bool) -> bool:
        """Whether the strategy is idle once ``action`` is taken."""
        if action in (LEFT, RIGHT) and not tracked:
            self._run = self._run + 1 if self._run and action != self._last else 1
            self._last = action
        else:
            self.reset()
        return self.config.moves > 0 and self._run >= self.config.moves


def idle_point(
    actions: Sequence[int], tracked: Sequence[bool], config: IdleConfig | None = None
) -> tuple[int, int] | None:
    """Where an episode's strategy became idle: (index of the action that made it idle, timed
    steps done by then), or None if it never did.

    A stay with nothing tracked takes no time in the environment, so it is not counted; every
    other action is a timed step (the episode's ``P`` has one entry per timed step after P_0).
    """
    watch, time = IdleWatch(config), 0
    for k, (action, held) in enumerate(zip(actions, tracked, strict=True)):
        time += int(action != STAY or held)
        if watch.update(action, held):
            return k, time
    return None


__all__ = ["IdleConfig", "IdleWatch", "LapGuard", "idle_point"]
