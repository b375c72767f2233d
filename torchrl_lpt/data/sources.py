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
DONE_KEYS = (("next", "done"), ("next", "terminated"), ("next", "truncated"))


def _keys(td) -> set:
    return set(td.keys(True))


def _done_flags(td, done_keys=DONE_KEYS) -> torch.Tensor:
    keys = [k for k in done_keys if k in _keys(td)]
    if not keys:
        raise KeyError(f"TED data needs one of the done keys {list(done_keys)}; found keys "
                       f"{sorted(map(str, td.keys(True, True)))}")
    done = torch.zeros(td.shape, dtype=torch.bool)
    for k in keys:
        done |= td.get(k).reshape(td.shape).bool()
    return done


def _ted_observation(td, keys) -> np.ndarray:
    parts = []
    for key in keys:
        if key not in _keys(td):
            raise KeyError(f"TED data has no observation key {key!r}; found {sorted(map(str, td.keys(True, True)))}")
        parts.append(td.get(key).reshape(td.shape[0], -1).float())
    return torch.cat(parts, -1).numpy()


def _ted_terminated(td, done_keys=DONE_KEYS) -> np.ndarray | None:
    """``[N]`` termination flags: ``("next", "terminated")``, else ``done & ~truncated``; None if neither says."""
    keys = _keys(td)
    terminated = next((k for k in done_keys if _leaf(k) == "terminated"), None)
    truncated = next((k for k in done_keys if _leaf(k) == "truncated"), None)
    if terminated in keys:
        return td.get(terminated).reshape(-1).bool().numpy()
    if truncated in keys:
        return (_done_flags(td, done_keys) & ~td.get(truncated).reshape(-1).bool()).numpy()
    return None


def _leaf(key) -> str:
    return key if isinstance(key, str) else key[-1]


def _as_tensordict(data):
    """A TorchRL replay buffer or storage -> its content (storage order); a tensordict as it is."""
    from tensordict import TensorDictBase
    from torchrl.data import ReplayBuffer
    from torchrl.data.replay_buffers.storages import Storage

    if isinstance(data, ReplayBuffer):
        data = data.storage
    if isinstance(data, Storage):
        if not len(data):
            raise ValueError("TED data: the storage is empty")
        return data.get(torch.arange(len(data)))
    if not isinstance(data, TensorDictBase):
        raise TypeError(f"TED data must be a TensorDict, a TorchRL replay buffer or a storage, got {type(data).__name__}")
    return data


def episodes_from_ted(
    data,
    *,
    episode_key=None,
    traj_key=None,
    observation_keys: Sequence = ("observation",),
    action_key="action",
    reward_key=("next", "reward"),
    done_keys: Sequence = DONE_KEYS,
    action_mask_key="action_mask",
    discrete: bool | None = None,
    n_actions: int | None = None,
    drop_incomplete: bool = False,
) -> tuple[list[Episode], int | None]:
    """Split step-wise TED data into whole episodes.

    Args:
        data: TorchRL's step-wise layouts: a ``TensorDict`` of transitions ``[N]``, or
            ``[B, T]`` (time last: a collector's output, a batch of ``env.rollout``);
            a TorchRL replay buffer (e.g. with a ``SliceSampler``) or its storage, read
            whole in storage order. Each step has ``observation``, ``action``,
            ``("next", "reward")`` and a done flag (``done_keys``).

    Keyword Args:
        episode_key / traj_key: key of the episode id (``traj_key`` is TorchRL's
            ``SliceSampler`` name for it; give one of them); default: the first present of
            ``("collector", "traj_ids")``, ``"episode"``, ``"episode_id"``, ``"traj_ids"``.
            Without one, data is split at done flags (each row of ``[B, T]`` on its own).
        observation_keys: keys concatenated (flattened, in this order) into the
            observation vector (nested keys fine, e.g. ``[("agent", "obs")]``).
        action_key, reward_key, action_mask_key: where the steps keep them.
        done_keys: the done flags, ORed (``("next", "terminated")`` and ``("next", "truncated")``
            among them also tell how each trajectory ended).
        discrete: whether actions are discrete; default: integer or bool actions are.
        n_actions: number of discrete actions, needed for integer actions.
        drop_incomplete: drop trajectories without a done flag at their last step
            (e.g. a collector's unfinished ones) instead of raising.

    Returns:
        ``(episodes, n_actions)``.
    """
    if episode_key is not None and traj_key is not None and episode_key != traj_key:
        raise ValueError(f"give episode_key or traj_key, not both ({episode_key!r}, {traj_key!r})")
    episode_key = traj_key if episode_key is None else episode_key
    done_keys = tuple(done_keys)
    td = _as_tensordict(data)
    if episode_key is None:
        episode_key = next((k for k in _EPISODE_KEYS if k in _keys(td)), None)
    elif episode_key not in _keys(td):
        raise KeyError(f"TED data has no episode key {episode_key!r}; found {sorted(map(str, td.keys(True, True)))}")
    if td.ndim > 2 or not td.numel():
        raise ValueError(f"TED data must be [N] or [B, T] and non-empty, got shape {tuple(td.shape)}")
    if td.ndim == 2:
        if episode_key is None:
            # rows are separate time series: an episode ends at a done flag or at the row's end
            done2 = _done_flags(td, done_keys)
            B, T = done2.shape
            segment = done2.long().cumsum(1) - done2.long()  # [B, T], increments after each done
            td = td.clone(False)
            episode_key = "_episode"
            td.set(episode_key, torch.arange(B)[:, None] * (T + 1) + segment)
        td = td.reshape(-1)
    done = _done_flags(td, done_keys).numpy()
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
    for key in (action_key, reward_key):
        if key not in _keys(td):
            raise KeyError(f"TED data has no {key!r}; found {sorted(map(str, td.keys(True, True)))}")
    action = td.get(action_key)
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
    reward = td.get(reward_key).reshape(-1).double().numpy()
    mask = td.get(action_mask_key).bool().numpy() if action_mask_key in _keys(td) else None
    terminated = _ted_terminated(td, done_keys)
    next_keys = [k if isinstance(k, tuple) else (k,) for k in observation_keys]
    has_next = all(("next", *k) in _keys(td) for k in next_keys)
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
