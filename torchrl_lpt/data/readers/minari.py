"""Minari datasets from a local root -> :class:`Episode` lists; their summaries.

The root and the paths are :mod:`torchrl_lpt.data.minari_io`'s (shared with the writer).
"""
from __future__ import annotations

from typing import Iterator, Mapping

import numpy as np
from gymnasium import spaces

from ..episode import Episode
from ..flatten import flatten_observation
from ..minari_io import dataset_exists, dataset_path, describe, minari_root, missing_dataset_error
from ._common import continuous, one_hot, refuse_incomplete
from .kitchen import is_kitchen_dataset, kitchen_metadata, kitchen_task_rewards

__all__ = ["load_minari_dataset", "episodes_from_minari", "iter_minari_episodes", "dataset_summary",
           "format_summary"]


def load_minari_dataset(dataset_id: str, root=None, download: bool = False):
    """Open a Minari dataset from the local root (downloading it first if asked).

    Raises:
        FileNotFoundError: the dataset is not under the root (and ``download`` is
            False); the message lists the datasets that are, the generators, and the
            closest of those names (:func:`missing_dataset_error`).
    """
    import minari

    with minari_root(root) as path:
        if not dataset_exists(dataset_id, path):
            if not download:
                raise missing_dataset_error(dataset_id, path)
            dataset_path(dataset_id, path)  # a malformed id fails here, not inside Minari's downloader
            minari.download_dataset(dataset_id)
        return minari.load_dataset(dataset_id)


def episodes_from_minari(dataset) -> tuple[list[Episode], int | None]:
    """Read every episode of a ``MinariDataset`` (:func:`iter_minari_episodes`, into a list).

    Returns:
        ``(episodes, n_actions)``, ``n_actions`` None for continuous actions.
    """
    act_space = dataset.action_space
    n_actions = int(act_space.n) if isinstance(act_space, spaces.Discrete) else None
    return list(iter_minari_episodes(dataset)), n_actions


def iter_minari_episodes(dataset) -> Iterator[Episode]:
    """The episodes of a ``MinariDataset``, one at a time (read from its files as they are asked for).

    Dict observations are flattened (:mod:`torchrl_lpt.data.flatten`); the last
    observation of each episode (after the last action) becomes
    ``final_observation``, and ``terminations[-1]`` gives ``terminated``. Discrete
    actions become one-hot and ``infos["action_mask"]`` ``[T+1, n]`` becomes
    ``action_mask`` ``[T, n]`` (the post-terminal entry dropped).

    Franka Kitchen data (:func:`~torchrl_lpt.data.readers.kitchen.is_kitchen_dataset`) get the
    evaluation env's rewards instead of the stored ones, +1 at each target task's first
    completion (:func:`~torchrl_lpt.data.readers.kitchen.kitchen_task_rewards`), so a
    trajectory's return is the number of tasks it completed, as D4RL scores kitchen.

    Raises ``ValueError`` (after the last episode) if some episodes have no done flag at their end.
    """
    obs_space, act_space = dataset.observation_space, dataset.action_space
    n_actions = int(act_space.n) if isinstance(act_space, spaces.Discrete) else None
    source = f"Minari dataset {dataset.spec.dataset_id!r}"
    kitchen = is_kitchen_dataset(dataset)
    incomplete = []
    for ep in dataset.iterate_episodes():
        if not (ep.terminations[-1] or ep.truncations[-1]):
            incomplete.append(int(ep.id))
        obs = flatten_observation(ep.observations, obs_space)
        obs, final = obs[:-1], obs[-1]
        if n_actions is None:
            action, mask = continuous(ep.actions), None
        else:
            action = one_hot(ep.actions, n_actions, source)
            mask = ep.infos.get("action_mask") if ep.infos else None
            mask = None if mask is None else np.asarray(mask, dtype=bool)[: len(action)]
        reward = kitchen_task_rewards(ep.observations) if kitchen else np.asarray(ep.rewards, dtype=np.float64)
        yield Episode(obs, action, reward, mask,
                      terminated=bool(ep.terminations[-1]), final_observation=final)
    refuse_incomplete(incomplete, source)


def dataset_summary(dataset_id: str, root=None) -> dict:
    """Size, trajectory count and return / length statistics of a stored dataset.

    Returns:
        dict with ``dataset_id``, ``path``, ``total_steps``, ``total_episodes``,
        ``size_mb``, ``return`` and ``length`` (each ``mean``, ``std``, ``min``,
        ``max``), ``ref_min_score`` / ``ref_max_score`` (None if absent) and our
        generator settings under ``generator`` (None if absent).
    """
    dataset = load_minari_dataset(dataset_id, root)
    rewards = _episode_rewards(dataset)
    returns, lengths = [float(np.sum(r)) for r in rewards], [len(r) for r in rewards]
    meta = dataset.storage.metadata
    refs = kitchen_metadata(dataset) if is_kitchen_dataset(dataset) else meta  # kitchen: D4RL's, on task counts
    return {
        "dataset_id": dataset_id,
        "path": str(dataset.storage.data_path.parent),
        "total_steps": int(dataset.total_steps),
        "total_episodes": int(dataset.total_episodes),
        "size_mb": float(dataset.storage.get_size()),
        "return": describe(returns),
        "length": describe(lengths),
        "ref_min_score": refs.get("ref_min_score"),
        "ref_max_score": refs.get("ref_max_score"),
        "generator": meta.get("torchrl_lpt"),
    }


def _episode_rewards(dataset) -> list[np.ndarray]:
    """The ``[T]`` rewards of every episode (as the reader gives them), without decoding observations
    where the format allows."""
    if is_kitchen_dataset(dataset):  # the rewards come from the goal observations
        return [ep.reward for ep in iter_minari_episodes(dataset)]
    if dataset.storage.metadata.get("data_format") != "hdf5":
        return [ep.rewards for ep in dataset.iterate_episodes()]
    import h5py

    with h5py.File(dataset.storage.data_path / "main_data.hdf5", "r") as f:
        return [f[f"episode_{i}"]["rewards"][()] for i in dataset.episode_indices]


def format_summary(summary: Mapping) -> str:
    """Human-readable lines for :func:`dataset_summary`'s dict."""
    r, n = summary["return"], summary["length"]
    lines = [
        f"{summary['dataset_id']}  ({summary['path']}, {summary['size_mb']:.1f} MB)",
        f"  steps {summary['total_steps']:,}   trajectories {summary['total_episodes']:,}",
        f"  return  mean {r['mean']:.2f}  std {r['std']:.2f}  min {r['min']:.2f}  max {r['max']:.2f}",
        f"  length  mean {n['mean']:.1f}  std {n['std']:.1f}  min {n['min']:.0f}  max {n['max']:.0f}",
    ]
    if summary.get("ref_min_score") is not None:
        lines.append(f"  reference scores  ref_min {summary['ref_min_score']:.2f}  ref_max {summary['ref_max_score']:.2f}")
    return "\n".join(lines)
