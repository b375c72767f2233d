"""One fixed order for flattening Dict observations, for datasets and for evaluation envs.

Goal-conditioned envs (PointMaze, AntMaze, Franka Kitchen) observe a Dict. The
model sees one float32 vector, the concatenation of the Dict's leaves in this
order:

1. ``observation``, ``achieved_goal``, ``desired_goal`` (those present, in this
   order: the agent's own state, then where it is, then where it should be);
2. then any other top-level key, sorted by name;
3. a leaf that is itself a Dict (Kitchen's per-task goals) is flattened the same
   way, its keys sorted by name.

For PointMaze this gives ``[x, y, vx, vy, x, y, goal_x, goal_y]`` (8 values: the
achieved goal repeats the position, as the env reports it).

:func:`flatten_observation` applies the order to numpy data (datasets, whole
episodes at once); :func:`flatten_transform` builds the TorchRL transform that
applies it to an env's tensordict. Both derive the order from
:func:`observation_keys`, so they cannot drift apart.
"""
from __future__ import annotations

import numpy as np
from gymnasium import spaces

__all__ = ["GOAL_KEY_ORDER", "observation_keys", "flatten_observation", "flatten_transform"]

GOAL_KEY_ORDER = ("observation", "achieved_goal", "desired_goal")


def _ordered(keys) -> list[str]:
    first = [k for k in GOAL_KEY_ORDER if k in keys]
    return first + sorted(k for k in keys if k not in GOAL_KEY_ORDER)


def observation_keys(space: spaces.Space) -> list[tuple[str, ...]]:
    """The leaves of a Dict observation space, as key paths, in flattening order.

    Returns ``[]`` for a non-Dict space (its observation is used as is).
    """
    if not isinstance(space, spaces.Dict):
        return []
    keys = []
    for key in _ordered(space.spaces):
        sub = space.spaces[key]
        if isinstance(sub, spaces.Dict):
            keys += [(key, *path) for path in observation_keys(sub)]
        elif isinstance(sub, spaces.Box):
            keys.append((key,))
        else:
            raise TypeError(f"observation leaf {key!r} is a {type(sub).__name__}; only Box leaves can be flattened")
    return keys


def _leaf_space(space: spaces.Space, path: tuple[str, ...]) -> spaces.Space:
    for key in path:
        space = space.spaces[key]
    return space


def flatten_observation(observation, space: spaces.Space) -> np.ndarray:
    """Flatten one observation or a stack of them.

    Args:
        observation: a Dict observation whose leaves are ``[*leaf_shape]`` or
            ``[T, *leaf_shape]`` arrays (a Minari episode), or an array for a
            non-Dict ``space``.
        space: the observation space.

    Returns:
        float32 ``[obs_dim]`` or ``[T, obs_dim]``.
    """
    keys = observation_keys(space)
    if not keys:
        obs = np.asarray(observation, dtype=np.float32)
        lead = obs.shape[: obs.ndim - len(space.shape)]
        return obs.reshape(*lead, -1)
    parts = []
    for path in keys:
        leaf = observation
        for key in path:
            leaf = leaf[key]
        leaf = np.asarray(leaf, dtype=np.float32)
        lead = leaf.shape[: leaf.ndim - len(_leaf_space(space, path).shape)]
        parts.append(leaf.reshape(*lead, -1))
    return np.concatenate(parts, axis=-1)


def flatten_transform(space: spaces.Space, out_key: str = "observation"):
    """TorchRL transform giving an env the vector of :func:`flatten_observation`.

    For a Dict space: ``CatTensors`` over :func:`observation_keys` (``sort=False``,
    the leaves deleted) into ``out_key``; where leaves were nested (Kitchen's
    ``achieved_goal`` / ``desired_goal``), ``RemoveEmptySpecs`` drops the Dicts
    they leave empty (``ParallelEnv`` refuses empty specs); then float64 -> float32.
    For a Box space: only the float32 cast.

    Returns:
        a ``torchrl.envs.Compose`` to pass to ``TransformedEnv``.
    """
    from torchrl.envs import CatTensors, Compose, DoubleToFloat, RemoveEmptySpecs

    keys = observation_keys(space)
    transforms = []
    if keys:
        in_keys = [path[0] if len(path) == 1 else path for path in keys]
        transforms.append(CatTensors(in_keys=in_keys, out_key=out_key, del_keys=True, sort=False))
        if any(len(path) > 1 for path in keys):
            transforms.append(RemoveEmptySpecs())
    transforms.append(DoubleToFloat())
    return Compose(*transforms)
