"""TorchRL's step-wise data (TED tensordicts ``[N]`` / ``[B, T]``, replay buffers, storages) -> :class:`Episode` lists.

What :meth:`~torchrl_lpt.data.TrajectoryDataset.from_ted` reads.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from ..episode import Episode
from ._common import continuous, one_hot, refuse_incomplete, segments_at_done

__all__ = ["DONE_KEYS", "episodes_from_ted"]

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
        refuse_incomplete([i for i, c in enumerate(complete) if not c], "TED data",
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
        action, n_actions = continuous(action.float().numpy()), None
    elif action.ndim == 1 or action.shape[-1] == 1:  # action indices
        if n_actions is None:
            raise ValueError("TED data with discrete action indices needs n_actions to one-hot encode them")
        action = one_hot(action.numpy(), n_actions, "TED data")
    else:  # already one-hot
        action = continuous(action.float().numpy())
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
