"""Which worker lane a game session lives on, and where its ticks fall: the one rule.

The simulator's independent workers are *lanes* (`Simulation.lanes`: the inference worker
processes, or 1 for a thread). A session with simulator key ``key`` lives on lane
``key % lanes`` for its whole life: its env is on that worker (`ShardedSimulation` routes its
resets, steps and closes there), the tick scheduler keeps at most one request in flight per lane,
and the lane's tick grid is offset by ``lane / lanes`` of a period, so the workers' computations
interleave with the other lanes' socket work instead of landing all at once.
"""

from __future__ import annotations


def lane_count(sim: object) -> int:
    """How many lanes ``sim`` has (its ``lanes`` attribute; 1 when it has none)."""
    return max(1, int(getattr(sim, "lanes", 1)))


def lane_of(key: int, lanes: int) -> int:
    """The lane of the session with simulator key ``key``."""
    return key % lanes


def tick_offset(lane: int, lanes: int, period: float) -> float:
    """Seconds lane ``lane``'s tick grid is shifted by: ``lane / lanes`` of a ``period``."""
    return period * lane / lanes
