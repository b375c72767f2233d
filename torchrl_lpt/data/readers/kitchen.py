"""Franka Kitchen data (Minari's ``D4RL/kitchen/*``): the return D4RL scores, the number of target tasks completed.

Kitchen observes a Dict: ``observation`` ``[59]`` and, per target task, ``achieved_goal[task]`` (the
task's object joints, straight from ``data.qpos``) and ``desired_goal[task]`` (their goal). The
evaluation env (``FrankaKitchen-v1`` with ``remove_task_when_completed=True``, D4RL's protocol)
rewards each target task once, +1 at the first step after which
``|achieved_goal[task] - desired_goal[task]| < BONUS_THRESH`` (0.3, gymnasium-robotics'
``kitchen_env.py``), so its return is the count of tasks completed, 0-4, scored against D4RL's
references 0 / 4.

A dataset's stored rewards need not be on that scale: Minari's generation script records the
demonstrations with ``remove_task_when_completed=False``, where every step is rewarded with the
number of target tasks in their goal state at that step, so a summed episode counts task-*steps*.
:func:`kitchen_task_rewards` recomputes the evaluation env's rewards from the observations
themselves, so that the training return ``y`` and the score of an evaluation episode measure the same
thing. The flattening (:mod:`torchrl_lpt.data.flatten`) is the one every other Dict observation gets:
``observation``, then ``achieved_goal``, then ``desired_goal``, the tasks of each sorted by name.
"""
from __future__ import annotations

from typing import Mapping

import numpy as np
from gymnasium import spaces

__all__ = ["BONUS_THRESH", "kitchen_tasks", "is_kitchen_dataset", "kitchen_task_rewards", "kitchen_metadata"]

# gymnasium-robotics' franka_kitchen/kitchen_env.py BONUS_THRESH (D4RL's kitchen_envs.py uses the same 0.3).
BONUS_THRESH = 0.3


def kitchen_tasks(space: spaces.Space) -> list[str] | None:
    """The target tasks of a kitchen observation space (the keys of its ``desired_goal`` Dict,
    sorted), or None when the space is not a kitchen one."""
    if not isinstance(space, spaces.Dict):
        return None
    goals = [space.spaces.get(k) for k in ("achieved_goal", "desired_goal")]
    if "observation" not in space.spaces or not all(isinstance(g, spaces.Dict) for g in goals):
        return None
    if set(goals[0].spaces) != set(goals[1].spaces):
        return None
    return sorted(goals[1].spaces)


def is_kitchen_dataset(dataset) -> bool:
    """Whether a ``MinariDataset`` holds Franka Kitchen data: its env is ``FrankaKitchen-*`` (or, without
    an env spec, its id names kitchen) and its observations carry per-task goal Dicts."""
    if kitchen_tasks(dataset.observation_space) is None:
        return False
    env_spec = dataset.spec.env_spec
    env_id = getattr(env_spec, "id", None) or ""
    return "frankakitchen" in env_id.lower() or (not env_id and "kitchen" in dataset.spec.dataset_id.lower())


def kitchen_task_rewards(observations: Mapping, tasks=None, threshold: float = BONUS_THRESH) -> np.ndarray:
    """The evaluation env's step rewards for one recorded episode: +1 at each target task's first completion.

    Args:
        observations: the episode's Dict observations, ``[T+1, ...]`` leaves (Minari's layout: the reset
            observation, then one per step), with ``achieved_goal`` / ``desired_goal`` Dicts of tasks.
        tasks: the target tasks (default: every task of ``desired_goal``).
        threshold: the completion distance (``BONUS_THRESH``).

    Returns:
        float64 ``[T]``; ``reward[t]`` is the number of tasks first within ``threshold`` of their goal
        after step ``t`` (so the sum is the number of tasks completed during the episode). A task
        undone later is not rewarded again, and one already at its goal at reset is rewarded at
        step 0, as the env's ``step`` would.
    """
    achieved, desired = observations["achieved_goal"], observations["desired_goal"]
    tasks = sorted(desired) if tasks is None else list(tasks)
    missing = [t for t in tasks if t not in achieved or t not in desired]
    if missing:
        raise KeyError(f"kitchen observations have no goal entries for tasks {missing}; found {sorted(desired)}")
    n_steps = len(np.asarray(achieved[tasks[0]])) - 1
    if n_steps < 1:
        raise ValueError(f"a kitchen episode needs observations [T+1] with T >= 1, got {n_steps + 1} observations")
    reward = np.zeros(n_steps, dtype=np.float64)
    for task in tasks:
        a, d = np.asarray(achieved[task], dtype=np.float64), np.asarray(desired[task], dtype=np.float64)
        a, d = a.reshape(len(a), -1)[1:], d.reshape(len(d), -1)[1:]  # after each step
        done = np.flatnonzero(np.linalg.norm(a - d, axis=-1) < threshold)
        if done.size:
            reward[done[0]] += 1.0
    return reward


def kitchen_metadata(dataset) -> dict:
    """What a kitchen dataset adds to ``TrajectoryDataset.metadata``: its tasks, how its rewards were made,
    and the reference scores of a task count, 0 and the number of target tasks (D4RL's kitchen
    references, ``infos.py``: 0 / 4, the four target tasks). Reference scores stored with the dataset
    are kept under ``stored_ref_min_score`` / ``stored_ref_max_score``: they may be on the scale of the
    stored rewards, not of the task count."""
    tasks = kitchen_tasks(dataset.observation_space)
    ref_min, ref_max = 0.0, float(len(tasks))
    meta = dataset.storage.metadata
    out = {"kitchen_tasks": tasks, "reward_relabel": "kitchen_task_completions", "bonus_thresh": BONUS_THRESH,
           "ref_min_score": ref_min, "ref_max_score": ref_max}
    for key in ("ref_min_score", "ref_max_score"):
        if meta.get(key) is not None:
            out[f"stored_{key}"] = meta[key]
    return out
