"""``Episode``: one trajectory as every reader yields it, the check a dataset makes of it, and the padding
and normalisation statistics that turn episodes into trajectory-return rows.

The readers (:mod:`torchrl_lpt.data.readers`) end in lists of :class:`Episode`;
:class:`~torchrl_lpt.data.TrajectoryDataset` and :mod:`~torchrl_lpt.data.memmap` pad them into
trajectory-return pairs. The step rewards, how each trajectory ended (terminated or truncated) and the
observation after its last action travel along for the baselines (DT's return-to-go, CQL / IQL
transitions); LPT reads only their sum.
"""
from __future__ import annotations

from typing import NamedTuple, Sequence

import numpy as np
import torch
from tensordict import TensorDict

from .references import lpt_return_scale

__all__ = ["Episode", "check_episode", "pad_episodes", "return_normalisation", "MIN_STD"]

MIN_STD = 1e-6


def return_normalisation(returns, *, source: str, metadata: dict, return_loc: float | None = None,
                         return_scale: float | None = None) -> tuple[float, float]:
    """``(return_loc, return_scale)`` for the returns of a dataset: the model uses ``(y - loc) / scale``.

    A ``return_scale`` given wins (``return_loc`` then defaults to 0). Else the scale the data names
    (``metadata["return_scale"]``, our generators' official LPT scale) or the official LPT scale of its
    family (maze2d 100, locomotion 1000, ...: the paper's setting, with ``loc`` 0). Else, for data of
    your own (a collector's output, a replay buffer, a Minari or HDF5 file of another task), the
    returns' own mean and standard deviation, as the observations are normalised (a constant return:
    scale 1).

    Args:
        returns: ``[n_traj]`` the trajectories' returns, data units.
    """
    scale = return_scale if return_scale is not None else (metadata.get("return_scale")
                                                            or lpt_return_scale(source))
    if scale is not None:
        return float(0.0 if return_loc is None else return_loc), float(scale)
    y = torch.as_tensor(np.asarray(returns, dtype=np.float64))
    std = float(y.std(unbiased=False)) if len(y) > 1 else 0.0
    loc = float(y.mean()) if return_loc is None else float(return_loc)
    return loc, (std if std >= MIN_STD else 1.0)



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


def check_episode(ep: Episode, first: Episode, where: str) -> None:
    """Equal lengths within the episode, finite values, equal feature shapes across episodes."""
    fields = [f for f in Episode.STEP_FIELDS if getattr(ep, f) is not None]
    lengths = {f: len(getattr(ep, f)) for f in fields}
    if len(set(lengths.values())) != 1 or not lengths["reward"]:
        raise ValueError(f"{where} has mismatched or zero lengths {lengths}")
    for f in ("observation", "action", "reward"):
        # a NaN would otherwise surface as a "non-finite loss" at the first gradient step
        bad = ~np.isfinite(np.asarray(getattr(ep, f), dtype=np.float64))
        if bad.any():
            step = int(np.argwhere(bad)[0][0])
            raise ValueError(f"{where}: {f} has NaN/inf at step {step} (of {lengths[f]}); "
                             "drop or repair such trajectories before building the dataset")
    if (ep.action_mask is None) != (first.action_mask is None):
        raise ValueError(f"{where}: action_mask must be given for every trajectory or for none")
    for f in fields:
        if getattr(ep, f).shape[1:] != getattr(first, f).shape[1:]:
            raise ValueError(f"{where}: {f} has feature shape {getattr(ep, f).shape[1:]}, "
                             f"trajectory 0 has {getattr(first, f).shape[1:]}")
    if ep.final_observation is not None and np.shape(ep.final_observation) != ep.observation.shape[1:]:
        raise ValueError(f"{where}: final_observation has shape {np.shape(ep.final_observation)}, "
                         f"expected the observation's {ep.observation.shape[1:]}")


def pad_episodes(episodes: Sequence[Episode], horizon: int | None = None) -> TensorDict:
    """Right-pad episodes into the ``[n_traj, H_max]`` tensordict of the contract (``H_max``: ``horizon``
    or the longest of them)."""
    n = len(episodes)
    horizon = max(len(ep.reward) for ep in episodes) if horizon is None else horizon
    lengths = np.array([len(ep.reward) for ep in episodes], dtype=np.int64)
    valid = np.arange(horizon)[None, :] < lengths[:, None]  # [n, H]

    def stack(field: str, dtype) -> torch.Tensor:
        first = getattr(episodes[0], field)
        out = np.zeros((n, horizon, *first.shape[1:]), dtype=dtype)
        out[valid] = np.concatenate([getattr(ep, field) for ep in episodes])
        return torch.from_numpy(out)

    data = TensorDict(
        {
            "observation": stack("observation", np.float32),
            "action": stack("action", np.float32),
            "reward": stack("reward", np.float32),
            "return": torch.tensor([ep.reward.sum() for ep in episodes], dtype=torch.float32),
            "mask": torch.from_numpy(valid),
            "length": torch.from_numpy(lengths),
            "traj_index": torch.arange(n),
        },
        batch_size=[n],
    )
    if episodes[0].action_mask is not None:
        data["action_mask"] = stack("action_mask", bool)
    # per-trajectory facts for the baselines, kept only where every trajectory has them
    if all(ep.terminated is not None for ep in episodes):
        data["terminated"] = torch.tensor([bool(ep.terminated) for ep in episodes])
    if all(ep.final_observation is not None for ep in episodes):
        data["final_observation"] = torch.from_numpy(np.stack([ep.final_observation for ep in episodes])
                                                     .astype(np.float32))
    return data
