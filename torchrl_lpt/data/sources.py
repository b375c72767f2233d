"""Readers: Minari episodes, TED tensordicts / replay buffers and D4RL HDF5 files -> :class:`Episode` lists.

Every reader ends in the same list of :class:`Episode`, which
:class:`~torchrl_lpt.data.TrajectoryDataset` pads into trajectory-return pairs.
The step rewards, how each trajectory ended (terminated or truncated) and the
observation after its last action travel along for the baselines (DT's
return-to-go, CQL / IQL transitions); LPT reads only their sum.
"""
from __future__ import annotations

from pathlib import Path
from typing import Iterator, NamedTuple, Sequence

import numpy as np
import torch
from gymnasium import spaces

from .flatten import flatten_observation

__all__ = ["Episode", "episodes_from_minari", "episodes_from_ted", "episodes_from_hdf5", "segments_at_done"]


class Episode(NamedTuple):
    """One trajectory, ``T`` steps.

    Attributes:
        observation: float32 ``[T, obs_dim]`` (flattened, un-normalised).
        action: float32 ``[T, act_dim]``; one-hot ``[T, n_actions]`` when discrete.
        reward: float64 ``[T]`` step rewards.
        action_mask: bool ``[T, n_actions]`` legal actions, or None.
        terminated: whether the last step ended the task (True) or the trajectory was cut
            (False: truncated, a timeout, or the end of the data); None when the source
            does not say.
        final_observation: float32 ``[obs_dim]``, the observation after the last action
            (a value target bootstraps from it when the trajectory was truncated), or None.
    """

    observation: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    action_mask: np.ndarray | None = None
    terminated: bool | None = None
    final_observation: np.ndarray | None = None

    # the fields with one entry per step
    STEP_FIELDS = ("observation", "action", "reward", "action_mask")


def _one_hot(actions: np.ndarray, n: int, source: str) -> np.ndarray:
    actions = np.asarray(actions).reshape(-1).astype(np.int64)
    if actions.size and (actions.min() < 0 or actions.max() >= n):
        raise ValueError(f"{source}: discrete actions must lie in [0, {n}), got range [{actions.min()}, {actions.max()}]")
    return np.eye(n, dtype=np.float32)[actions]


def _continuous(actions: np.ndarray) -> np.ndarray:
    actions = np.asarray(actions, dtype=np.float32)
    return actions.reshape(len(actions), -1)


def _refuse_incomplete(incomplete: Sequence, source: str, hint: str = "") -> None:
    if len(incomplete):
        shown = list(incomplete[:10])
        raise ValueError(
            f"{source}: {len(incomplete)} trajectories have no done flag (terminated or truncated) at their last "
            f"step, e.g. {shown}; a trajectory-return pair needs the whole trajectory.{hint}"
        )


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

    Raises ``ValueError`` (after the last episode) if some episodes have no done flag at their end.
    """
    obs_space, act_space = dataset.observation_space, dataset.action_space
    n_actions = int(act_space.n) if isinstance(act_space, spaces.Discrete) else None
    source = f"Minari dataset {dataset.spec.dataset_id!r}"
    incomplete = []
    for ep in dataset.iterate_episodes():
        if not (ep.terminations[-1] or ep.truncations[-1]):
            incomplete.append(int(ep.id))
        obs = flatten_observation(ep.observations, obs_space)
        obs, final = obs[:-1], obs[-1]
        if n_actions is None:
            action, mask = _continuous(ep.actions), None
        else:
            action = _one_hot(ep.actions, n_actions, source)
            mask = ep.infos.get("action_mask") if ep.infos else None
            mask = None if mask is None else np.asarray(mask, dtype=bool)[: len(action)]
        yield Episode(obs, action, np.asarray(ep.rewards, dtype=np.float64), mask,
                      terminated=bool(ep.terminations[-1]), final_observation=final)
    _refuse_incomplete(incomplete, source)


def segments_at_done(done: np.ndarray) -> list[tuple[int, int]]:
    """``[start, stop)`` of each run of steps ending at a done flag; a trailing run without one is included."""
    stops = [int(i) + 1 for i in np.flatnonzero(done)]
    if not stops or stops[-1] != len(done):
        stops.append(len(done))
    return list(zip([0] + stops[:-1], stops))


_EPISODE_KEYS = (("collector", "traj_ids"), "episode", "episode_id", "traj_ids")


def _done_flags(td) -> torch.Tensor:
    keys = [k for k in (("next", "done"), ("next", "terminated"), ("next", "truncated")) if k in td.keys(True)]
    if not keys:
        raise KeyError(f"TED data needs ('next', 'done'|'terminated'|'truncated'); found keys {sorted(map(str, td.keys(True, True)))}")
    done = torch.zeros(td.shape, dtype=torch.bool)
    for k in keys:
        done |= td.get(k).reshape(td.shape).bool()
    return done


def _ted_observation(td, keys) -> np.ndarray:
    parts = []
    for key in keys:
        if key not in td.keys(True):
            raise KeyError(f"TED data has no observation key {key!r}; found {sorted(map(str, td.keys(True, True)))}")
        parts.append(td.get(key).reshape(td.shape[0], -1).float())
    return torch.cat(parts, -1).numpy()


def _ted_terminated(td) -> np.ndarray | None:
    """``[N]`` termination flags: ``("next", "terminated")``, else ``done & ~truncated``; None if neither says."""
    keys = td.keys(True)
    if ("next", "terminated") in keys:
        return td.get(("next", "terminated")).reshape(-1).bool().numpy()
    if ("next", "truncated") in keys:
        return (_done_flags(td) & ~td.get(("next", "truncated")).reshape(-1).bool()).numpy()
    return None


def episodes_from_ted(
    data,
    *,
    episode_key=None,
    observation_keys: Sequence = ("observation",),
    discrete: bool | None = None,
    n_actions: int | None = None,
    drop_incomplete: bool = False,
) -> tuple[list[Episode], int | None]:
    """Split TED transitions (a collector's output or a replay buffer of them) into episodes.

    Args:
        data: a ``TensorDict`` of transitions, ``[N]`` or ``[n_envs, T]`` (time
            last), with ``observation``, ``action``, ``("next", "reward")`` and
            ``("next", "done" | "terminated" | "truncated")``; or a replay buffer
            holding them (read in storage order).

    Keyword Args:
        episode_key: key of the episode id ``[N]``; default: the first present of
            ``("collector", "traj_ids")``, ``"episode"``, ``"episode_id"``,
            ``"traj_ids"``. Without one, ``[N]`` data is split at done flags.
        observation_keys: keys concatenated (flattened, in this order) into the
            observation vector.
        discrete: whether actions are discrete; default: integer or bool actions are.
        n_actions: number of discrete actions, needed for integer actions.
        drop_incomplete: drop trajectories without a done flag at their last step
            (e.g. a collector's unfinished ones) instead of raising.

    Returns:
        ``(episodes, n_actions)``.
    """
    from torchrl.data import ReplayBuffer

    td = data[:] if isinstance(data, ReplayBuffer) else data
    if episode_key is None:
        episode_key = next((k for k in _EPISODE_KEYS if k in td.keys(True)), None)
    if td.ndim > 1:
        if episode_key is None:
            raise ValueError(f"TED data of shape {tuple(td.shape)} needs an episode id key (tried {_EPISODE_KEYS})")
        td = td.reshape(-1)
    if td.ndim != 1 or not td.shape[0]:
        raise ValueError(f"TED data is empty (shape {tuple(td.shape)})")
    done = _done_flags(td).numpy()
    if episode_key is None:
        rows = [np.arange(a, b) for a, b in segments_at_done(done)]
    else:
        ids = td.get(episode_key).reshape(-1).numpy()
        order = np.argsort(ids, kind="stable")  # groups ids, keeps time order within each
        _, first = np.unique(ids[order], return_index=True)
        rows = sorted(np.split(order, first[1:]), key=lambda r: r[0])
    complete = [bool(done[r[-1]]) for r in rows]
    if not drop_incomplete:
        _refuse_incomplete([i for i, c in enumerate(complete) if not c], "TED data",
                           " Pass drop_incomplete=True to drop them.")
    rows = [r for r, c in zip(rows, complete) if c]
    if not rows:
        raise ValueError("TED data holds no complete trajectory")

    obs = _ted_observation(td, observation_keys)
    action = td.get("action")
    if discrete is None:
        discrete = not torch.is_floating_point(action)
    if not discrete:
        action, n_actions = _continuous(action.float().numpy()), None
    elif action.ndim == 1 or action.shape[-1] == 1:  # action indices
        if n_actions is None:
            raise ValueError("TED data with discrete action indices needs n_actions to one-hot encode them")
        action = _one_hot(action.numpy(), n_actions, "TED data")
    else:  # already one-hot
        action = _continuous(action.float().numpy())
        n_actions = action.shape[-1]
    reward = td.get(("next", "reward")).reshape(-1).double().numpy()
    mask = td.get("action_mask").bool().numpy() if "action_mask" in td.keys() else None
    terminated = _ted_terminated(td)
    next_keys = [k if isinstance(k, tuple) else (k,) for k in observation_keys]
    has_next = all(("next", *k) in td.keys(True) for k in next_keys)
    next_obs = _ted_observation(td, [("next", *k) for k in next_keys]) if has_next else None
    episodes = [Episode(obs[r], action[r], reward[r], None if mask is None else mask[r],
                        terminated=None if terminated is None else bool(terminated[r[-1]]),
                        final_observation=None if next_obs is None else next_obs[r[-1]])
                for r in rows]
    return episodes, n_actions


_HDF5_KEYS = ("observations", "actions", "rewards", "terminals", "timeouts")


def episodes_from_hdf5(path: str | Path) -> list[Episode]:
    """Split a D4RL-style HDF5 file into episodes at ``terminals | timeouts``.

    The file holds ``observations`` ``[N, obs_dim]``, ``actions`` ``[N, act_dim]``,
    ``rewards``, ``terminals``, ``timeouts`` ``[N]``, and optionally
    ``next_observations`` ``[N, obs_dim]`` (D4RL's locomotion files have it: the
    last one of each trajectory becomes ``final_observation``). As in D4RL's
    loaders and the official LPT code, the steps after the last done flag form a
    last trajectory (not terminated: the data end there). A trajectory is
    ``terminated`` when its last step has ``terminals`` set.
    """
    import h5py

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no HDF5 file at {path}")
    with h5py.File(path, "r") as f:
        missing = [k for k in _HDF5_KEYS if k not in f]
        if missing:
            raise KeyError(f"{path}: missing datasets {missing}; expected {list(_HDF5_KEYS)}, found {sorted(f.keys())}")
        arrays = {k: f[k][()] for k in _HDF5_KEYS}
        next_obs = f["next_observations"][()] if "next_observations" in f else None
    lengths = {k: len(v) for k, v in arrays.items()}
    if len(set(lengths.values())) != 1:
        raise ValueError(f"{path}: all datasets must have the same length N, got {lengths}")
    if not lengths["rewards"]:
        raise ValueError(f"{path}: the file holds no transitions")
    done = arrays["terminals"].astype(bool) | arrays["timeouts"].astype(bool)
    if not done.any():
        raise ValueError(f"{path}: no step has terminals or timeouts set, so trajectories cannot be delimited")
    obs = arrays["observations"].astype(np.float32).reshape(lengths["rewards"], -1)
    action = _continuous(arrays["actions"])
    reward = arrays["rewards"].astype(np.float64).reshape(-1)
    terminal = arrays["terminals"].astype(bool).reshape(-1)
    if next_obs is not None:
        next_obs = next_obs.astype(np.float32).reshape(len(obs), -1)
        if next_obs.shape != obs.shape:
            raise ValueError(f"{path}: next_observations has shape {next_obs.shape}, observations {obs.shape}")
    return [Episode(obs[a:b], action[a:b], reward[a:b], terminated=bool(terminal[b - 1]),
                    final_observation=None if next_obs is None else next_obs[b - 1])
            for a, b in segments_at_done(done)]
