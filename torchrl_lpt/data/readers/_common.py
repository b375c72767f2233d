"""What the readers share: action encodings, the refusal of trajectories without an end, splitting at done flags."""
from __future__ import annotations

from typing import Sequence

import numpy as np

__all__ = ["one_hot", "continuous", "refuse_incomplete", "segments_at_done"]


def one_hot(actions: np.ndarray, n: int, source: str) -> np.ndarray:
    actions = np.asarray(actions).reshape(-1).astype(np.int64)
    if actions.size and (actions.min() < 0 or actions.max() >= n):
        raise ValueError(f"{source}: discrete actions must lie in [0, {n}), got range [{actions.min()}, {actions.max()}]")
    return np.eye(n, dtype=np.float32)[actions]


def continuous(actions: np.ndarray) -> np.ndarray:
    actions = np.asarray(actions, dtype=np.float32)
    return actions.reshape(len(actions), -1)


def refuse_incomplete(incomplete: Sequence, source: str, hint: str = "") -> None:
    if len(incomplete):
        shown = list(incomplete[:10])
        raise ValueError(
            f"{source}: {len(incomplete)} trajectories have no done flag (terminated or truncated) at their last "
            f"step, e.g. {shown}; a trajectory-return pair needs the whole trajectory.{hint}"
        )


def segments_at_done(done: np.ndarray) -> list[tuple[int, int]]:
    """``[start, stop)`` of each run of steps ending at a done flag; a trailing run without one is included."""
    stops = [int(i) + 1 for i in np.flatnonzero(done)]
    if not stops or stops[-1] != len(done):
        stops.append(len(done))
    return list(zip([0] + stops[:-1], stops))
