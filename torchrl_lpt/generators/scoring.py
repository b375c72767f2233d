"""Reference scores measured by rollouts: D4RL's ``ref_min`` (uniform random actions) and ``ref_max``
(the expert), on a generated dataset's own evaluation env. The normalisation itself is
:func:`torchrl_lpt.data.normalized_score`.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

__all__ = ["average_return", "reference_scores"]


def average_return(env, policy: Callable, episodes: int, seed: int) -> float:
    """Mean undiscounted return of ``policy`` over ``episodes`` episodes of a gymnasium ``env``.

    The first reset is seeded with ``seed``; the env's own time limit ends episodes.
    """
    obs, _ = env.reset(seed=seed)
    returns = []
    for _ in range(episodes):
        total, done = 0.0, False
        while not done:
            obs, reward, terminated, truncated, _ = env.step(policy(obs))
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
        obs, _ = env.reset()
    return float(np.mean(returns))


def reference_scores(make_env: Callable, expert: Callable, *, episodes: int = 100, seed: int = 0) -> tuple[float, float]:
    """D4RL-style ``(ref_min, ref_max)`` measured on an evaluation env.

    Args:
        make_env: ``() -> gymnasium.Env``, the evaluation env.
        expert: ``(env) -> policy``, the expert policy for that env.

    Keyword Args:
        episodes: episodes per policy (D4RL: 100).
        seed: seeds the envs and the random policy's action sampling.

    Returns:
        ``(mean return of uniform random actions, mean return of the expert)``.
    """
    env = make_env()
    env.action_space.seed(seed)
    ref_min = average_return(env, lambda _: env.action_space.sample(), episodes, seed)
    env = make_env()
    ref_max = average_return(env, expert(env), episodes, seed)
    return ref_min, ref_max
